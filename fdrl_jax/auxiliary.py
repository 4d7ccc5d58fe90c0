"""The auxiliary model (AM): regulates the actor's loss through a meta-gradient (paper Eq. 4-9,
docs/design.md §2.2). Called at every actor-update step, after the regular actor step."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from fdrl_jax.diagnostics import tree_norm
from fdrl_jax.replay import Batch
from fdrl_jax.sparse import apply_masks
from fdrl_jax.td3 import ADAM_B2, ADAM_EPS, TD3, AgentState, adam_step, actor_loss, td_target

NORM_FLOOR = 1e-6  # guards the normalized step's divisor only where theta-hat's outputs are all ~0


def aux_actor_step(td3: TD3, aux_variables: dict, actor_variables: dict, batch: Batch, scale=None) -> dict:
    """theta-bar_mu = theta_mu + alpha_aux * scale * grad_theta_mu L_a, L_a = mean_D0 theta-hat(phi(s), s, a)
    (Eq. 5), divided by mean_D0 |theta-hat| (a constant for the step in theta) under `--aux.step normalized`.

    `scale`: params-shaped per-weight factors (`adam_scale`, for `--aux.step adam`), or None.
    Differentiable in `aux_variables` (this is what the meta-gradient flows through)."""
    return _aux_step(td3, aux_variables, actor_variables, batch, scale)[0]


def _aux_step(td3: TD3, aux_variables: dict, actor_variables: dict, batch: Batch, scale=None) -> tuple[dict, jax.Array]:
    """(`aux_actor_step`'s theta-bar, the step's L2 norm, from the masked step itself)."""
    masks = actor_variables["masks"]

    def aux_value(actor_params):
        _, phi = td3.actor.apply({"params": actor_params, "masks": masks}, batch.obs)
        values = td3.aux.apply(aux_variables, phi, batch.obs, batch.action)
        return jnp.mean(values), jnp.mean(jnp.abs(values))

    if td3.aux_step == "normalized":
        # L_a in units of its own scale, so that the step does not grow with the return's; the divisor is
        # a constant for the step in theta but not for the meta-gradient, which flows through it too
        (_, size), grads = jax.value_and_grad(aux_value, has_aux=True)(actor_variables["params"])
        grads = jax.tree.map(lambda g: g / jnp.maximum(size, NORM_FLOOR), grads)
    else:
        grads = jax.grad(lambda p: aux_value(p)[0])(actor_variables["params"])
    if scale is not None:
        grads = jax.tree.map(jnp.multiply, grads, scale)
    step = apply_masks(jax.tree.map(lambda g: td3.aux_step_size * g, grads), masks)
    return jax.tree.map(jnp.add, actor_variables["params"], step), tree_norm(step)


def adam_scale(td3: TD3, actor_opt_state) -> dict | None:
    """1 / (sqrt(nu-hat) + eps) of the actor's Adam state (its bias-corrected second moment), the factor
    by which the actor's own optimizer scales a gradient, for `--aux.step adam`; None for the plain step.
    A constant for the meta-gradient."""
    if td3.aux_step != "adam":
        return None
    nu = optax.tree_utils.tree_get(actor_opt_state, "nu")
    count = optax.tree_utils.tree_get(actor_opt_state, "count")
    correction = 1.0 - ADAM_B2 ** jnp.maximum(count, 1).astype(jnp.float32)
    return jax.lax.stop_gradient(jax.tree.map(lambda v: 1.0 / (jnp.sqrt(v / correction) + ADAM_EPS), nu))


def aux_loss(
    td3: TD3, aux_params, agent: AgentState, batch: Batch, aux_batch: Batch, j1: jax.Array, y_aux: jax.Array
) -> tuple[jax.Array, tuple]:
    """L1 + L2 as a function of the auxiliary model's params (Eq. 7-8).

    L2 = tanh(J2 - J1), with J2 = -mean_{D0aux} Q1(s^, pi_{theta-bar}(s^)) after the auxiliary step.
    L1 ("td") = mean_{D0aux} (y^ - theta-hat(phi(s^), s^, a^))^2, or 0 ("literal": Eq. 7 as printed
    does not depend on theta-hat). Returns (loss, (theta-bar_mu params, info))."""
    aux_variables = {"params": aux_params, "masks": agent.aux.masks}
    scale = adam_scale(td3, agent.actor.opt_state)
    actor_bar, step = _aux_step(td3, aux_variables, agent.actor.variables, batch, scale)
    j2 = actor_loss(td3, actor_bar, agent.actor.masks, agent.critic.variables, aux_batch.obs)
    l2 = jnp.tanh(j2 - j1)
    if td3.aux_l1 == "td":
        _, phi = td3.actor.apply(agent.actor.variables, aux_batch.obs)
        pred = td3.aux.apply(aux_variables, jax.lax.stop_gradient(phi), aux_batch.obs, aux_batch.action)
        l1 = jnp.mean((y_aux - pred) ** 2)
    else:
        l1 = jnp.zeros(())
    return l1 + l2, (actor_bar, {"aux_l1": l1, "aux_l2": l2, "aux_j1": j1, "aux_j2": j2, "aux_step_norm": step})


def update_aux(td3: TD3, agent: AgentState, batch: Batch, aux_batch: Batch, key: jax.Array) -> tuple[AgentState, dict]:
    """Steps 2-6 of docs/design.md §2.2: J1, the meta-gradient of L1 + L2 (Adam on the auxiliary model),
    and the actor keeping theta-bar_mu (computed with the auxiliary model before its update)."""
    j1 = jax.lax.stop_gradient(
        actor_loss(td3, agent.actor.params, agent.actor.masks, agent.critic.variables, aux_batch.obs)
    )
    y_aux = td_target(td3, agent, aux_batch, key)
    (_, (actor_bar, info)), grads = jax.value_and_grad(
        lambda p: aux_loss(td3, p, agent, batch, aux_batch, j1, y_aux), has_aux=True
    )(agent.aux.params)
    aux = adam_step(td3.aux_opt, agent.aux, grads)
    agent = agent.replace(aux=aux, actor=agent.actor.with_params(jax.lax.stop_gradient(actor_bar)))
    if td3.aux_l1 == "td":
        agent = _targets_after(agent, y_aux)
    return agent, info


def _targets_after(agent: AgentState, y_aux: jax.Array) -> AgentState:
    """The agent with its target networks made to depend on `y_aux`; their values are unchanged.

    y_aux reads the target networks, and the actor phase then soft-updates them. Nothing orders that
    read before the write, so XLA keeps the old targets in copies: both networks, at the end of the
    learning branch every step and in the actor conditional's idle branch every second step (1.2 MB
    per client and step on Pendulum). Adding an exact zero computed from y_aux makes the soft update
    wait for the read, and the targets are updated in place (tests/test_auxiliary.py). A non-finite
    y_aux would turn the targets non-finite too, as it already does the aux model and so the actor.
    `jax.lax.optimization_barrier` does not do this: XLA drops it before it inserts copies."""
    zero = 0.0 * jnp.sum(y_aux)
    actor_target, critic_target = jax.tree.map(lambda t: t + zero, (agent.actor_target, agent.critic_target))
    return agent.replace(actor_target=actor_target, critic_target=critic_target)
