"""SCCD (Mai et al., ACM TKDD 2023): server-client collaborative distillation, natively TD3 [code].

Each critic is split into a local feature block (s, a) -> H -> H, never sent, and a shared head
H -> H -> 1 (`SplitQNetwork`). Every round (one communication period):

- client upload: its actor, both heads, and per head `pseudo_samples` pseudo-features drawn from a Gaussian
  fitted (mean and full sample covariance) to its features of one replay batch, clipped at 0 (they are
  ReLU outputs), labelled by its own head [code]. The batch is a fresh replay sample at upload time [ours:
  the code uses the last training batch; same distribution]. The Gaussian is sampled exactly, without a
  Cholesky factor: mean + eps @ (F - mean) / sqrt(B - 1) has the sample covariance of F.
- server: FedAvg of the actors and of the heads (h), then a copy of h is distilled on the pooled pseudo-data
  of all clients (MSE, AdamW lr `distill_lr`, weight decay `distill_weight_decay`, `distill_epochs` epochs
  in minibatches of `pseudo_samples`) -> h_dist [code]. Under ST the distillation runs after the pruning,
  within the pruned masks, so h_dist has the layer budgets too [ours].
- client download: actor <- averaged actor, heads <- h; the actor target and the critic target heads move
  toward the averaged actor and h_dist by a soft update of `target_tau` [code]; then `critic_steps` Adam
  steps (the critic's own optimizer) on p * TD + (1 - p) * MSE([Q1; Q2], h_dist(own features)) with
  p = `td_weight`, the target of the MSE term held fixed [ours], and only once the client is past its
  warm-up [ours: no TD learning happens before it].
- in the last `late_actor_fraction` of the rounds one extra pure -Q1 actor step follows each download [code].

The actor is updated every `policy_delay` env steps as in TD3 and averaged every round [ours: SCCD's
code averages it every L actor updates; one period for both keeps one compiled round]. Evaluation is the
global (averaged) actor on every client's environment.
"""
from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
import optax

from envs.dynamic import DynamicEnv
from fdrl_jax.config import local_steps
from fdrl_jax.networks import Features, SparseMLP
from fdrl_jax.replay import replay_sample
from fdrl_jax.sparse import apply_masks
from fdrl_jax.strategies.base import Strategy, average_network, broadcast_global_actor, uniform_weights
from fdrl_jax.td3 import SparseNet, adam_step, make_td3_for, soft_update, td_target, update_actor


def head_variables(critic_variables: dict) -> dict:
    """The shared heads (both critics, leading axis 2) of split-critic variables."""
    return {"params": critic_variables["params"]["head"], "masks": critic_variables["masks"]["head"]}


def with_head(critic_variables: dict, head: dict) -> dict:
    return {"params": {**critic_variables["params"], "head": head["params"]},
            "masks": {**critic_variables["masks"], "head": head["masks"]}}


def pseudo_features(key: jax.Array, features: jax.Array, n: int) -> jax.Array:
    """n draws from N(mean, sample covariance) of `features` (B, H), clipped at 0."""
    b = features.shape[0]
    mean = jnp.mean(features, axis=0)
    eps = jax.random.normal(key, (n, b), features.dtype)
    return jnp.maximum(mean + eps @ (features - mean) / jnp.sqrt(max(b - 1, 1)), 0.0)


def make_sccd(config, env: DynamicEnv, average: str = "mean", td_weight: float = 0.1, critic_steps: int = 20,
              pseudo_samples: int = 256, distill_epochs: int = 10, distill_lr: float = 1e-3,
              distill_weight_decay: float = 1e-2, target_tau: float = 0.01,
              late_actor_fraction: float = 0.25) -> Strategy:
    td3 = make_td3_for(config, env)
    hidden, xi = config.td3.hidden, td3.q1.xi
    head_net = SparseMLP((hidden,), 1, xi)
    features_of, heads_apply = _split_critic(Features((hidden, hidden), xi), head_net)
    distil = _make_distil(head_net, optax.adamw(distill_lr, weight_decay=distill_weight_decay), pseudo_samples,
                          distill_epochs)

    def upload(client, server=None):
        agent = client.agent
        k_batch, k_draw = jax.random.split(jax.random.fold_in(client.key, 0x5CCD))
        batch = replay_sample(client.buffer, k_batch, config.td3.batch_size)
        heads = head_variables(agent.critic.variables)
        feats = features_of(agent.critic.variables, batch.obs, batch.action)
        pseudo = jax.vmap(lambda k, f: pseudo_features(k, f, pseudo_samples))(jax.random.split(k_draw, 2), feats)
        return {"actor": agent.actor.variables, "head": heads, "pseudo_features": pseudo,
                "pseudo_labels": heads_apply(heads, pseudo)}

    def aggregate(server, payloads, weights):
        return server, {"actor": average_network(payloads["actor"], weights, average),
                        "head": average_network(payloads["head"], weights, average)}

    def commit(server, global_payload, payloads):
        key, k_distil = jax.random.split(server["key"])
        head_dist, _ = distil(global_payload["head"], payloads["pseudo_features"], payloads["pseudo_labels"],
                              k_distil)
        global_payload = {**global_payload, "head_dist": head_dist}
        return {"global": global_payload, "key": key, "round": server["round"] + 1}, global_payload

    late_after = int(round((1.0 - late_actor_fraction) * config.rounds))  # rounds done before the extra steps
    return Strategy(
        name="sccd",
        init_server=_init_server,
        upload=upload,
        aggregate=aggregate,
        commit=commit,
        download=functools.partial(_download, target_tau=target_tau),
        after_download=_make_after_download(config, td3, features_of, heads_apply, td_weight, critic_steps,
                                            late_after),
        eval_actor=broadcast_global_actor,
        weights=uniform_weights,
        doc={
            "critics": "split: local feature block (s,a)->H->H, shared head H->H->1 [code]",
            "shared": "actor, both heads, pseudo-features and their labels [code]",
            "pseudo_features": f"{pseudo_samples} per head from the Gaussian of one fresh replay batch's features [ours]",
            "server_distill": f"{distill_epochs} epochs AdamW lr {distill_lr} wd {distill_weight_decay} [code]",
            "client_distill": f"{critic_steps} steps of {td_weight} TD + {1 - td_weight:g} MSE to h_dist, after warm-up [code/ours]",
            "targets": f"soft update tau {target_tau} toward the averaged actor and h_dist [code]",
            "late_actor": f"one extra -Q1 step per round in the last {late_actor_fraction:g} of rounds [code]",
            "actor_period": "averaged every round [ours]",
            "st": "heads and actor pruned after averaging; h_dist distilled within the pruned masks [ours]",
            "aux_model": "local, never uploaded [ours]",
            "average": average,
        },
    )


def _split_critic(features_net: Features, head_net: SparseMLP) -> tuple[Callable, Callable]:
    """(features_of, heads_apply) of the two split critics."""
    def features_of(critic_variables, obs, action):
        """(2, B, H): each critic's features of (s, a)."""
        x = jnp.concatenate([obs, action], -1)
        net = lambda v: features_net.apply({"params": v["params"]["features"], "masks": v["masks"]["features"]}, x)
        return jax.vmap(net)(critic_variables)

    def heads_apply(heads, features):
        """Heads (leading 2) on features (2, B, H) -> (2, B)."""
        return jax.vmap(lambda v, f: head_net.apply(v, f)[0][..., 0])(heads, features)

    return features_of, heads_apply


def _init_server(clients):
    first = jax.tree.map(lambda x: x[0], clients.agent)
    head = head_variables(first.critic.variables)
    return {"global": {"actor": first.actor.variables, "head": head, "head_dist": head},
            "key": jax.random.fold_in(clients.key[0], 0x5CCD), "round": jnp.zeros((), jnp.int32)}


def _make_distil(head_net: SparseMLP, distill_opt, pseudo_samples: int, distill_epochs: int) -> Callable:
    """The server's distillation of both averaged heads on the clients' pooled pseudo-data."""
    def distil_head(head: dict, x: jax.Array, y: jax.Array, key: jax.Array) -> tuple[dict, jax.Array]:
        """One head (no critic axis) fitted to (x (N, H), y (N,)); returns (variables, loss per epoch)."""
        steps = x.shape[0] // pseudo_samples

        def loss(params, idx):
            pred, _ = head_net.apply({"params": params, "masks": head["masks"]}, x[idx])
            return jnp.mean((pred[..., 0] - y[idx]) ** 2)

        def epoch(net, k):
            order = jax.random.permutation(k, x.shape[0])[: steps * pseudo_samples].reshape(steps, pseudo_samples)

            def step(net, idx):
                value, grads = jax.value_and_grad(loss)(net.params, idx)
                return adam_step(distill_opt, net, grads), value

            net, losses = jax.lax.scan(step, net, order)
            return net, jnp.mean(losses)

        net = SparseNet(head, distill_opt.init(head["params"]))
        net, losses = jax.lax.scan(epoch, net, jax.random.split(key, distill_epochs))
        return net.variables, losses

    def distil(head: dict, pseudo: jax.Array, labels: jax.Array, key: jax.Array) -> tuple[dict, jax.Array]:
        """Both heads on the pooled pseudo-data (K, 2, n, H) / (K, 2, n)."""
        x = jnp.swapaxes(pseudo, 0, 1).reshape(2, -1, pseudo.shape[-1])
        y = jnp.swapaxes(labels, 0, 1).reshape(2, -1)
        return jax.vmap(distil_head)(head, x, y, jax.random.split(key, 2))

    return distil


def _download(client, global_payload, server, target_tau: float):
    """Adopt the averaged actor and heads; targets move toward the averaged actor and h_dist."""
    agent = client.agent
    actor = global_payload["actor"]
    critic = with_head(agent.critic.variables, global_payload["head"])
    head_dist, head_masks = global_payload["head_dist"]["params"], global_payload["head"]["masks"]
    target_head = soft_update(head_dist, agent.critic_target["head"], head_masks, target_tau)
    agent = agent.replace(
        actor=agent.actor.replace(variables=actor),
        critic=agent.critic.replace(variables=critic),
        actor_target=soft_update(actor["params"], agent.actor_target, actor["masks"], target_tau),
        critic_target=apply_masks({**agent.critic_target, "head": target_head}, critic["masks"]),
    )
    return client.replace(agent=agent)


def _make_after_download(config, td3, features_of: Callable, heads_apply: Callable, td_weight: float,
                         critic_steps: int, late_after: int) -> Callable:
    """The client's critic steps on p TD + (1 - p) MSE to h_dist after warm-up, and the late extra actor step."""
    batch_size, n_local = config.td3.batch_size, local_steps(config)

    def distillation_loss(params, masks, batch, y, head_dist):
        critic = {"params": params, "masks": masks}
        feats = features_of(critic, batch.obs, batch.action)
        q = heads_apply(head_variables(critic), feats)
        target = jax.lax.stop_gradient(heads_apply(head_dist, feats))
        td = jnp.sum(jnp.mean((q - y) ** 2, axis=-1))
        mse = jnp.sum(jnp.mean((q - target) ** 2, axis=-1))
        return td_weight * td + (1.0 - td_weight) * mse

    def after_download(client, global_payload, server):
        key, k_steps, k_actor = jax.random.split(client.key, 3)

        def critic_step(agent, k):
            k_batch, k_target = jax.random.split(k)
            batch = replay_sample(client.buffer, k_batch, batch_size)
            y = td_target(td3, agent, batch, k_target)
            grads = jax.grad(distillation_loss)(agent.critic.params, agent.critic.masks, batch, y,
                                                global_payload["head_dist"])
            return agent.replace(critic=adam_step(td3.critic_opt, agent.critic, grads)), None

        def critic_round(agent):
            return jax.lax.scan(critic_step, agent, jax.random.split(k_steps, critic_steps))[0]

        def late_actor(agent):
            return update_actor(td3, agent, replay_sample(client.buffer, k_actor, batch_size))[0]

        past_warmup = server["round"] * n_local >= config.td3.warmup_steps
        agent = jax.lax.cond(past_warmup, critic_round, lambda a: a, client.agent)
        agent = jax.lax.cond(past_warmup & (server["round"] > late_after), late_actor, lambda a: a, agent)
        return client.replace(agent=agent, key=key)

    return after_download
