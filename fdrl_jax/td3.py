"""TD3 for one client (paper Eq. 1-3, docs/design.md §2.1) over sparse networks.

Everything here is written for one client and one batch; the round vmaps it over clients.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from fdrl_jax.config import Config
from fdrl_jax.diagnostics import tree_norm
from fdrl_jax.networks import Actor, AuxModel, DoubleCritic, DoubleSplitCritic, QNetwork, SplitQNetwork, init_sparse
from fdrl_jax.replay import Batch
from fdrl_jax.sparse import apply_masks, er_xi, reset_moments

Tree = Any


@struct.dataclass
class SparseNet:
    """One network: its Flax variables `{"params", "masks"}` and the optimizer state of "params"."""

    variables: dict
    opt_state: Any

    @property
    def params(self) -> Tree:
        return self.variables["params"]

    @property
    def masks(self) -> Tree:
        return self.variables["masks"]

    def with_params(self, params: Tree) -> "SparseNet":
        return self.replace(variables={"params": params, "masks": self.masks})


@struct.dataclass
class AgentState:
    """A TD3 learner. Targets hold params only: they are gated by the online networks' masks."""

    actor: SparseNet
    critic: SparseNet  # both critics, stacked on a leading axis of 2
    actor_target: Tree
    critic_target: Tree
    aux: SparseNet | None  # the auxiliary model when AM is on


ADAM_B2, ADAM_EPS = 0.999, 1e-8  # optax's defaults, named: AM's adam step reads the actor's second moment
NETWORKS = ("actor", "critic", "aux")  # the agent's trained networks; its targets follow actor and critic


def adopt_masks(agent: AgentState, nets: dict[str, SparseNet], keep: dict[str, Tree]) -> AgentState:
    """`agent` with `nets` (by name) in place of its networks, each one's Adam moments set to 0 where its
    `keep` (masks-shaped, boolean) is False, and the targets gated by the new masks. What both drop/grow
    and adopting downloaded masks (ST) must do to keep the optimizer and the targets in step."""
    agent = agent.replace(**{n: net.replace(opt_state=reset_moments(net.opt_state, net.params, keep[n]))
                             for n, net in nets.items()})
    return agent.replace(actor_target=apply_masks(agent.actor_target, agent.actor.masks),
                         critic_target=apply_masks(agent.critic_target, agent.critic.masks))


class TD3(NamedTuple):
    """Static pieces of a client's learner: modules, optimizers and hyperparameters."""

    actor: Actor
    critic: Any  # DoubleCritic, or DoubleSplitCritic for SCCD
    q1: QNetwork | SplitQNetwork
    aux: AuxModel | None
    actor_opt: optax.GradientTransformation
    critic_opt: optax.GradientTransformation
    aux_opt: optax.GradientTransformation | None
    obs_dim: int
    act_dim: int
    max_action: float
    gamma: float
    tau: float
    policy_noise: float
    noise_clip: float
    aux_step_size: float
    aux_l1: str
    aux_step: str


def make_td3(config: Config, obs_dim: int, act_dim: int, max_action: float) -> TD3:
    """The learner of `config`. SCCD's critics are split into a local feature block and a shared head
    (one layer deeper than TD3's); every other method uses TD3's (s, a) -> H -> H -> 1 critics."""
    t = config.td3
    xi = er_xi(config.sparse.sparsity, t.hidden) if config.st and config.sparse.sparsity > 0 else None
    split = config.method == "sccd"
    return TD3(
        actor=Actor(act_dim, max_action, t.hidden, xi),
        critic=(DoubleSplitCritic if split else DoubleCritic)(t.hidden, xi),
        q1=(SplitQNetwork if split else QNetwork)(t.hidden, xi),
        aux=AuxModel(t.hidden, xi) if config.am else None,
        actor_opt=optax.adam(t.actor_lr, b2=ADAM_B2, eps=ADAM_EPS),
        critic_opt=optax.adam(t.critic_lr, b2=ADAM_B2, eps=ADAM_EPS),
        aux_opt=optax.adam(config.aux.lr, b2=ADAM_B2, eps=ADAM_EPS) if config.am else None,
        obs_dim=obs_dim,
        act_dim=act_dim,
        max_action=max_action,
        gamma=t.gamma,
        tau=t.tau,
        policy_noise=t.policy_noise,
        noise_clip=t.noise_clip,
        aux_step_size=config.aux.step_size,  # resolved by validate
        aux_l1=config.aux.l1,
        aux_step=config.aux.step,
    )


def make_td3_for(config: Config, env) -> TD3:
    """The learner of `config` for `env`'s observations and actions: the one that the client update and
    the strategies that need it (FRD's distillation, SCCD's split critics) each build, alike."""
    return make_td3(config, env.obs_dim, env.act_dim, env.max_action)


def init_agent(td3: TD3, weight_key: jax.Array, mask_key: jax.Array) -> AgentState:
    """Dense initial weights come from `weight_key` (shared by clients: the server's initial model);
    masks from `mask_key` (each client's own ER draw)."""
    obs, act = jnp.zeros(td3.obs_dim), jnp.zeros(td3.act_dim)
    kw, km = jax.random.split(weight_key, 3), jax.random.split(mask_key, 3)
    actor = init_sparse(td3.actor, kw[0], km[0], obs)
    critic = init_sparse(td3.critic, kw[1], km[1], obs, act)
    aux = None
    if td3.aux is not None:
        phi = jnp.zeros(td3.actor.hidden)
        av = init_sparse(td3.aux, kw[2], km[2], phi, obs, act)
        aux = SparseNet(av, td3.aux_opt.init(av["params"]))
    return AgentState(
        actor=SparseNet(actor, td3.actor_opt.init(actor["params"])),
        critic=SparseNet(critic, td3.critic_opt.init(critic["params"])),
        actor_target=actor["params"],
        critic_target=critic["params"],
        aux=aux,
    )


def q1_variables(critic_variables: dict) -> dict:
    """The first critic's variables, to apply as a plain QNetwork."""
    return jax.tree.map(lambda x: x[0], critic_variables)


def target_action(td3: TD3, agent: AgentState, next_obs: jax.Array, key: jax.Array) -> jax.Array:
    """Target policy smoothing: pi'(s') + clip(N(0, sigma), -c, c), clipped to the action box."""
    a, _ = td3.actor.apply({"params": agent.actor_target, "masks": agent.actor.masks}, next_obs)
    noise = jax.random.normal(key, a.shape) * td3.policy_noise * td3.max_action
    limit = td3.noise_clip * td3.max_action
    return jnp.clip(a + jnp.clip(noise, -limit, limit), -td3.max_action, td3.max_action)


def td_target(td3: TD3, agent: AgentState, batch: Batch, key: jax.Array) -> jax.Array:
    """y = r + gamma (1 - terminated) min_i Q'_i(s', a~)  (Eq. 2); no gradient flows into it."""
    a_next = target_action(td3, agent, batch.next_obs, key)
    q_next = td3.critic.apply({"params": agent.critic_target, "masks": agent.critic.masks}, batch.next_obs, a_next)
    y = batch.reward + td3.gamma * (1.0 - batch.terminated) * jnp.min(q_next, axis=0)
    return jax.lax.stop_gradient(y)


def critic_loss(td3: TD3, params: Tree, masks: Tree, batch: Batch, y: jax.Array) -> tuple[jax.Array, jax.Array]:
    """sum_i mean_B (Q_i(s, a) - y)^2 over both critics (Eq. 2). Returns (loss, Q values (2, B))."""
    q = td3.critic.apply({"params": params, "masks": masks}, batch.obs, batch.action)
    return jnp.sum(jnp.mean((q - y) ** 2, axis=-1)), q


def actor_loss(td3: TD3, params: Tree, masks: Tree, critic_variables: dict, obs: jax.Array) -> jax.Array:
    """-mean_B Q1(s, pi(s)) (the policy-gradient step of Eq. 3)."""
    a, _ = td3.actor.apply({"params": params, "masks": masks}, obs)
    return -jnp.mean(td3.q1.apply(q1_variables(critic_variables), obs, a))


def adam_step(opt: optax.GradientTransformation, net: SparseNet, grads: Tree) -> SparseNet:
    return adam_step_and_norm(opt, net, grads)[0]


def adam_step_and_norm(opt: optax.GradientTransformation, net: SparseNet, grads: Tree) -> tuple[SparseNet, jax.Array]:
    """The Adam step and its L2 norm, from the masked update itself (params are 0 outside the masks):
    a norm of new minus old params would keep the old ones alive, a copy of them every step."""
    updates, opt_state = opt.update(grads, net.opt_state, net.params)
    params = apply_masks(optax.apply_updates(net.params, updates), net.masks)
    return SparseNet({"params": params, "masks": net.masks}, opt_state), tree_norm(apply_masks(updates, net.masks))


def update_critic(td3: TD3, agent: AgentState, batch: Batch, key: jax.Array) -> tuple[AgentState, dict]:
    y = td_target(td3, agent, batch, key)
    (loss, q), grads = jax.value_and_grad(lambda p: critic_loss(td3, p, agent.critic.masks, batch, y), has_aux=True)(
        agent.critic.params
    )
    critic = adam_step(td3.critic_opt, agent.critic, grads)
    return agent.replace(critic=critic), {"critic_loss": loss, "q": jnp.mean(q), "q_abs_max": jnp.max(jnp.abs(q))}


ExtraLoss = Callable[[Tree], tuple[jax.Array, dict]]


def update_actor(
    td3: TD3, agent: AgentState, batch: Batch, extra_loss: ExtraLoss | None = None
) -> tuple[AgentState, dict]:
    """One Adam step on -mean Q1(s, pi(s)) plus a strategy's extra terms (e.g. FedKL's penalties)."""

    def loss_fn(params):
        loss = actor_loss(td3, params, agent.actor.masks, agent.critic.variables, batch.obs)
        if extra_loss is None:
            return loss, {}
        extra, info = extra_loss(params)
        return loss + extra, info

    (loss, info), grads = jax.value_and_grad(loss_fn, has_aux=True)(agent.actor.params)
    actor, step = adam_step_and_norm(td3.actor_opt, agent.actor, grads)
    return agent.replace(actor=actor), {"actor_loss": loss, "actor_step_norm": step, **info}


def soft_update(online: Tree, target: Tree, masks: Tree, tau: float) -> Tree:
    """theta' <- (tau theta + (1 - tau) theta') ⊙ M  (targets gated by the online masks)."""
    mixed = jax.tree.map(lambda o, t: tau * o + (1.0 - tau) * t, online, target)
    return apply_masks(mixed, masks)


def update_targets(td3: TD3, agent: AgentState) -> AgentState:
    return agent.replace(
        actor_target=soft_update(agent.actor.params, agent.actor_target, agent.actor.masks, td3.tau),
        critic_target=soft_update(agent.critic.params, agent.critic_target, agent.critic.masks, td3.tau),
    )
