"""Run configuration: typed, immutable, validated in Python before anything is traced.

Every field that a user may get wrong is checked by `validate`, which raises `ConfigError` naming the
field and what is allowed. The CLI turns that into a one-line message and exit status 2.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any


class ConfigError(ValueError):
    """A configuration value outside what is allowed; the message names the field."""

    def __init__(self, field_name: str, message: str):
        self.field = field_name
        super().__init__(f"{field_name}: {message}")


BUFFER_DTYPES = ("float32", "bfloat16", "float16")
UPDATE_ORDERS = ("insert-first", "sample-first")
AUX_STEPS = ("raw", "normalized", "adam")


@dataclass(frozen=True)
class TD3Config:
    """TD3 (Fujimoto et al. 2018) defaults; paper Eq. 1-3."""

    hidden: int = 256
    batch_size: int = 256
    # None = the task's default (envs.Task.td3_defaults), else TD3's: lr 3e-4, gamma 0.99, warm-up 1000
    actor_lr: float | None = None
    critic_lr: float | None = None
    gamma: float | None = None
    tau: float = 0.005
    policy_noise: float = 0.2  # times max_action
    noise_clip: float = 0.5  # times max_action
    policy_delay: int = 2
    exploration_noise: float = 0.1  # times max_action
    warmup_steps: int | None = None  # uniform random actions, no updates, per client; None = task's, else 1000
    buffer_size: int = 1_000_000  # capped at the run's steps per client
    # float32 | bfloat16 | float16: what the replay buffer stores (sampled batches are float32 again);
    # half of float32's memory, e.g. for the paper's MuJoCo schedule at many clients; rounds observations
    buffer_dtype: str = "float32"
    # insert-first (SB3's: step t's transition is stored before step t's update samples its batch) |
    # sample-first (step t's update samples the transitions before it; where the task's physics run on the
    # host, they then step beside the update: docs/design.md, "Physics beside the update")
    update_order: str = "insert-first"


@dataclass(frozen=True)
class SparseConfig:
    """Sparse training (ST), docs/design.md §2.3. Active only when the run's `st` switch is on."""

    sparsity: float = 0.5  # S; ER with xi = (1 - S) * hidden / 2
    topology_interval: int = 1000  # gradient steps between drop/grow
    drop_fraction: float = 0.1
    drop_schedule: str = "constant"  # constant | cosine
    prune: str = "layer"  # layer | global top-k after aggregation
    average: str = "mean"  # mean (zeros included, the paper's) | holders (mean over clients holding a weight)


@dataclass(frozen=True)
class AuxConfig:
    """Auxiliary model (AM), paper Eq. 4-9, docs/design.md §2.2. Active only when the run's `am` switch is on."""

    lr: float = 3e-4
    # alpha_aux of the differentiable actor step; None = AUX_STEP_FRACTION[step] x the actor's lr: the lr
    # itself ("alpha is the learning rate") for the normalized and adam steps; a tenth for the raw step, a
    # gradient of a value of the return's scale that the lr itself makes dominate the actor's update
    # (docs/design.md §2.2, RESULTS.md)
    step_size: float | None = None
    l1: str = "td"  # td (aux model's own TD loss) | literal (Eq. 7 as printed: zero gradient for the aux model)
    # the auxiliary step: raw (the gradient of L_a = mean theta-hat) | normalized (the gradient of
    # L_a / mean |theta-hat|, free of the return's scale; the default, as the raw step grows with Q until
    # the global model collapses) | adam (L_a's gradient scaled as the actor's Adam scales its own, by
    # 1 / (sqrt(nu-hat) + eps) of the actor's second moment)
    step: str = "normalized"
    # the auxiliary model: aggregate (uploaded, averaged and pruned with the global model, as the paper counts
    # it in each client's communication) | local (never leaves its client); FRD shares no weights: local
    share: str = "local"


@dataclass(frozen=True)
class EnvConfig:
    spread: float = 0.5  # per-client physical parameters within ±spread of nominal
    fluctuation: float = 0.1  # per-episode re-draw around the client's centre (clipped to ±spread)
    # which physical parameters vary: auto (the task's: all for the classic and Box2D tasks, none for
    # MuJoCo), none, or a comma list (MuJoCo: mass, friction)
    physics: str = "auto"
    obs_noise: float = 0.0  # psi: observations + psi * N(0, I), fresh every step (paper: 0, 1, 3 on MuJoCo)
    noise_mode: str = "additive"  # additive | append (psi * N(0, I_m) as m extra features)
    noise_features: int = 0  # m, for noise_mode append
    # physics engine of the MuJoCo tasks: auto (the faster for the run's batch on this platform, envs.mujoco.
    # default_backend) | mjx | mujoco (MuJoCo C on the host) | generalized | positional | spring (Brax's)
    backend: str = "auto"
    eval_episodes: int = 1  # per client per round, deterministic global actor


@dataclass(frozen=True)
class QAvgConfig:
    """QAvg's options (docs/baselines.md)."""

    reset_buffers: bool = False  # empty every client's replay buffer after each round, as Jin et al.'s code does


@dataclass(frozen=True)
class FedKLConfig:
    """FedKL's penalties (docs/baselines.md). Deterministic actor read as N(mu, (policy_std * max_action)^2)."""

    # FedKL's targets were set for Gaussian policies whose std is of order 1 in [-1, 1] action units (a
    # log-std near 0, where PPO and TRPO code starts it): 1.0 reads the actor on that scale. At TD3's
    # exploration noise (0.1) every KL is 100x larger: beta sits at its cap on most clients and the
    # square-root term pulls 10x harder, which holds Pendulum's actor near the round's global model
    # (RESULTS.md, FedKL's reading of the deterministic actor)
    policy_std: float = 1.0
    kl_target: float = 2e-4  # for KL(mu_old, mu)
    global_target: float = 7e-2  # for KL(mu_global, mu)
    beta: float = 1.0  # initial beta
    sigma: float = 1.0  # initial sigma (also its floor)
    snapshot_interval: int = 10  # actor updates between refreshes of mu_old


@dataclass(frozen=True)
class FRDConfig:
    """FRD's policy distillation on a public state set (docs/baselines.md)."""

    public_states: int = 5000  # states of a random policy in the nominal environment
    distill_steps: int = 10  # Adam steps per round after the averaged actions arrive
    distill_batch: int = 256
    coef: float = 1.0  # lambda


@dataclass(frozen=True)
class SCCDConfig:
    """SCCD's collaborative distillation of split critics (docs/baselines.md)."""

    td_weight: float | None = None  # p of p * TD + (1 - p) * MSE; None = 0.2 on LunarLander, else 0.1
    critic_steps: int = 20  # client critic steps after each download
    pseudo_samples: int = 256  # pseudo-features per head per client and round
    distill_epochs: int = 10  # server epochs over the pooled pseudo-data
    distill_lr: float = 1e-3
    distill_weight_decay: float = 1e-2
    target_tau: float = 0.01  # targets toward the averaged actor and the distilled heads, once per round
    late_actor_fraction: float = 0.25  # last fraction of rounds with one extra -Q1 actor step per round


@dataclass(frozen=True)
class AFedPGConfig:
    """AFedPG's server steps (docs/baselines.md)."""

    eta: float = 0.0  # server step size; 0 = the median norm of the first round's updates
    eta_decay: float = 1.0  # per round
    jitter: float = 0.3  # log-normal sigma of the per-round compute times


@dataclass(frozen=True)
class Config:
    task: str = "pendulum"
    # a paper label: X (the plain baseline), ST+X, AM+X or Ours+X (both modules)
    method: str = "Ours+QAvg"
    st: bool | None = None  # sparse-training switch; None = from the label; set, it overrides a bare X
    am: bool | None = None  # auxiliary-model switch; None = from the label
    clients: int = 5
    rounds: int | None = None  # None = the task's default
    local_steps: int | None = None  # env steps per client per round (N_c); None = the task's default
    seeds: int = 1  # runs batched as an outer vmapped axis
    seed: int = 0
    chunk_rounds: int = 10  # rounds per jitted call
    # each round, also evaluate every client's own actor before upload and, under ST, the aggregate before
    # its pruning (fdrl_jax.diagnostics): two more evaluations per client and round, on the same episodes
    diagnose_returns: bool = False
    td3: TD3Config = field(default_factory=TD3Config)
    sparse: SparseConfig = field(default_factory=SparseConfig)
    aux: AuxConfig = field(default_factory=AuxConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    qavg: QAvgConfig = field(default_factory=QAvgConfig)
    fedkl: FedKLConfig = field(default_factory=FedKLConfig)
    frd: FRDConfig = field(default_factory=FRDConfig)
    afedpg: AFedPGConfig = field(default_factory=AFedPGConfig)
    sccd: SCCDConfig = field(default_factory=SCCDConfig)

    def replace(self, **changes: Any) -> "Config":
        return dataclasses.replace(self, **changes)

    @property
    def label(self) -> str:
        """The paper's label: X, ST+X, AM+X or Ours+X."""
        prefix = {(True, True): "Ours+", (True, False): "ST+", (False, True): "AM+", (False, False): ""}
        return prefix[(self.st, self.am)] + DISPLAY_NAMES.get(self.method, self.method)

    @property
    def effective_sparsity(self) -> float:
        return self.sparse.sparsity if self.st else 0.0

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


DISPLAY_NAMES = {"qavg": "QAvg", "frl": "FRL", "fedkl": "FedKL", "frd": "FRD", "afedpg": "AFedPG", "sccd": "SCCD"}
AUX_STEP_FRACTION = {"raw": 0.1, "normalized": 1.0, "adam": 1.0}  # alpha_aux's default, times the actor's learning rate
TD3_DEFAULTS = {"actor_lr": 3e-4, "critic_lr": 3e-4, "gamma": 0.99, "warmup_steps": 1000}
METHOD_ALIASES = {"fedavg": "qavg", "qavg": "qavg", "frl": "frl", "fedkl": "fedkl", "frd": "frd", "afedpg": "afedpg",
                  "sccd": "sccd"}
SCCD_TD_WEIGHT = {"lunarlander": 0.2}  # SCCD's p per task; 0.1 elsewhere
PREFIXES = {"ours": (True, True), "st": (True, False), "am": (False, True)}


def parse_method(label: str) -> tuple[str, bool | None, bool | None]:
    """'Ours+QAvg' -> ('qavg', True, True); a bare 'FedAvg' -> ('qavg', None, None): the plain baseline
    unless the st/am switches are set explicitly."""
    parts = label.strip().lower().split("+")
    base = parts[-1]
    if base not in METHOD_ALIASES:
        allowed = ", ".join(sorted(METHOD_ALIASES))
        raise ConfigError("method", f"unknown method {label!r}; allowed: {allowed}, optionally prefixed by Ours+, ST+ or AM+")
    if len(parts) == 1:
        return METHOD_ALIASES[base], None, None
    if len(parts) != 2 or parts[0] not in PREFIXES:
        raise ConfigError("method", f"unknown prefix in {label!r}; allowed prefixes: Ours+, ST+, AM+")
    st, am = PREFIXES[parts[0]]
    return METHOD_ALIASES[base], st, am


def _check(cond: bool, name: str, message: str) -> None:
    if not cond:
        raise ConfigError(name, message)


def _choice(value: str, name: str, allowed: tuple[str, ...]) -> None:
    _check(value in allowed, name, f"got {value!r}; allowed: {', '.join(allowed)}")


def _check_finite(obj: Any, prefix: str = "") -> None:
    """Every float field finite (inf and nan pass the range checks' comparisons or break the run)."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            _check_finite(value, f"{prefix}{f.name}.")
        elif isinstance(value, float):
            _check(math.isfinite(value), prefix + f.name, f"got {value}; must be a finite number")


INT_LIMIT = 2**31  # counts are int32 on the device (JAX without x64)
SEED_LIMIT = 2**32  # jax.random.key keeps a seed's low 32 bits: 2**32 would be seed 0 again


def _check_ints(obj: Any, prefix: str = "") -> None:
    """Every integer field below INT_LIMIT (larger ones overflow on the device or in C)."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            _check_ints(value, f"{prefix}{f.name}.")
        elif isinstance(value, int) and not isinstance(value, bool) and f.name != "seed":
            _check(value < INT_LIMIT, prefix + f.name, f"got {value}; must be < 2**31 = {INT_LIMIT}")


def validate(config: Config) -> Config:
    """Check every field; return the config with the method label normalised and the task's defaults
    (rounds, TD3 settings, AM's step size, SCCD's TD weight) filled in."""
    import envs  # local: envs imports nothing from here

    _check_finite(config)
    _check_ints(config)
    _check(0 <= config.seed < SEED_LIMIT, "seed", f"got {config.seed}; must be an integer in [0, 2**32)")
    _check(envs.is_known_task(config.task), "task",
           f"unknown task {config.task!r}; allowed: {', '.join(sorted(envs.TASKS))}, or gym:<gymnasium id>")
    _, default_rounds, task_td3 = envs.task_defaults(config.task)
    resolved = {n: task_td3.get(n, TD3_DEFAULTS[n]) for n in TD3_DEFAULTS if getattr(config.td3, n) is None}
    config = config.replace(td3=dataclasses.replace(config.td3, **resolved),
                            rounds=default_rounds if config.rounds is None else config.rounds)
    config = _with_method_switches(config)
    _check_schedule(config)
    _check_td3(config.td3)
    _check_sparse(config.sparse)
    _choice(config.aux.step, "aux.step", AUX_STEPS)
    if config.aux.step_size is None:
        fraction = AUX_STEP_FRACTION[config.aux.step]
        config = config.replace(aux=dataclasses.replace(config.aux, step_size=fraction * config.td3.actor_lr))
    _check_aux(config.aux)
    _check_env(config.env, config.task)
    if config.sccd.td_weight is None:
        td_weight = SCCD_TD_WEIGHT.get(config.task, 0.1)
        config = config.replace(sccd=dataclasses.replace(config.sccd, td_weight=td_weight))
    _check_methods(config)
    return config


def _with_method_switches(config: Config) -> Config:
    """The method label (Ours+QAvg, ST+FedKL, ...) split into its base method and the st/am switches."""
    base, st, am = parse_method(config.method)
    for name, from_label in (("st", st), ("am", am)):
        explicit = getattr(config, name)
        _check(from_label is None or explicit is None or explicit == from_label, name,
               f"set {'on' if explicit else 'off'}, which conflicts with method {config.method!r};"
               " use a bare method name with the switches, or a label without them")
    return config.replace(method=base, st=bool(config.st) if st is None else st,
                          am=bool(config.am) if am is None else am)


def _check_schedule(config: Config) -> None:
    for name in ("clients", "rounds", "seeds", "chunk_rounds"):
        _check(getattr(config, name) >= 1, name, f"got {getattr(config, name)}; must be an integer >= 1")
    if config.local_steps is not None:
        _check(config.local_steps >= 1, "local_steps", f"got {config.local_steps}; must be an integer >= 1")
    _check(config.rounds * local_steps(config) < INT_LIMIT, "rounds",
           f"got {config.rounds} rounds x {local_steps(config)} local steps; a client's env steps must be < 2**31")


def _check_td3(t: TD3Config) -> None:
    _check(1 <= t.hidden and t.hidden**2 < INT_LIMIT, "td3.hidden",
           f"got {t.hidden}; must be an integer in [1, 46340] (a layer's hidden x hidden weights are indexed in int32)")
    _check(t.batch_size >= 1, "td3.batch_size", f"got {t.batch_size}; must be an integer >= 1")
    for name in ("actor_lr", "critic_lr"):
        _check(getattr(t, name) > 0, f"td3.{name}", f"got {getattr(t, name)}; must be > 0")
    _check(0 <= t.gamma <= 1, "td3.gamma", f"got {t.gamma}; must be in [0, 1]")
    _check(0 < t.tau <= 1, "td3.tau", f"got {t.tau}; must be in (0, 1]")
    for name in ("policy_noise", "noise_clip", "exploration_noise"):
        _check(getattr(t, name) >= 0, f"td3.{name}", f"got {getattr(t, name)}; must be >= 0")
    for name in ("policy_delay", "warmup_steps", "buffer_size"):
        _check(getattr(t, name) >= 1, f"td3.{name}", f"got {getattr(t, name)}; must be an integer >= 1")
    _choice(t.buffer_dtype, "td3.buffer_dtype", BUFFER_DTYPES)
    _choice(t.update_order, "td3.update_order", UPDATE_ORDERS)


def _check_sparse(s: SparseConfig) -> None:
    _check(0 <= s.sparsity < 1, "sparse.sparsity", f"got {s.sparsity}; must be in [0, 1)")
    _check(s.topology_interval >= 1, "sparse.topology_interval", f"got {s.topology_interval}; must be an integer >= 1")
    _check(0 <= s.drop_fraction <= 1, "sparse.drop_fraction", f"got {s.drop_fraction}; must be in [0, 1]")
    _choice(s.drop_schedule, "sparse.drop_schedule", ("constant", "cosine"))
    _choice(s.prune, "sparse.prune", ("layer", "global"))
    _choice(s.average, "sparse.average", ("mean", "holders"))


def _check_aux(a: AuxConfig) -> None:
    _check(a.lr > 0, "aux.lr", f"got {a.lr}; must be > 0")
    _check(a.step_size >= 0, "aux.step_size", f"got {a.step_size}; must be >= 0")
    _choice(a.l1, "aux.l1", ("td", "literal"))
    _choice(a.share, "aux.share", ("aggregate", "local"))


def _check_env(e: EnvConfig, task: str) -> None:
    import envs

    _check(0 <= e.spread < 1, "env.spread", f"got {e.spread}; must be in [0, 1)")
    _check(e.fluctuation >= 0, "env.fluctuation", f"got {e.fluctuation}; must be >= 0")
    _check(e.eval_episodes >= 1, "env.eval_episodes", f"got {e.eval_episodes}; must be an integer >= 1")
    _check(e.obs_noise >= 0, "env.obs_noise", f"got {e.obs_noise}; must be >= 0")
    _choice(e.noise_mode, "env.noise_mode", envs.NOISE_MODES)
    _check(e.noise_features >= 0, "env.noise_features", f"got {e.noise_features}; must be an integer >= 0")
    _check(e.noise_mode == "append" or e.noise_features == 0, "env.noise_features",
           f"got {e.noise_features}; only used with env.noise_mode append")
    _choice(e.backend, "env.backend", ("auto", *envs.BACKENDS))
    if e.physics not in ("auto", "none"):
        names = [p.strip() for p in e.physics.split(",")]
        allowed = sorted(envs.TASKS[task].nominal) if task in envs.TASKS else []
        bad = [p for p in names if p not in allowed]
        _check(not bad, "env.physics", f"got {bad[0] if bad else ''!r} for {task}; allowed: auto, none, or a comma"
               f" list of {', '.join(allowed) if allowed else '(this task has no physical parameters)'}")


def _check_methods(config: Config) -> None:
    """The options of the baselines (each read only by its own method, all checked)."""
    k, g, d, c = config.fedkl, config.afedpg, config.frd, config.sccd
    for name in ("policy_std", "kl_target", "global_target", "beta", "sigma"):
        _check(getattr(k, name) > 0, f"fedkl.{name}", f"got {getattr(k, name)}; must be > 0")
    _check(k.beta <= 20 and k.sigma <= 20, "fedkl.beta" if k.beta > 20 else "fedkl.sigma", "must be <= 20 (the clamp)")
    _check(k.snapshot_interval >= 1, "fedkl.snapshot_interval", f"got {k.snapshot_interval}; must be an integer >= 1")
    _check(g.eta >= 0, "afedpg.eta", f"got {g.eta}; must be >= 0 (0 = calibrate)")
    _check(0 < g.eta_decay <= 1, "afedpg.eta_decay", f"got {g.eta_decay}; must be in (0, 1]")
    _check(g.jitter >= 0, "afedpg.jitter", f"got {g.jitter}; must be >= 0")
    for name in ("public_states", "distill_steps", "distill_batch"):
        _check(getattr(d, name) >= 1, f"frd.{name}", f"got {getattr(d, name)}; must be an integer >= 1")
    _check(d.coef > 0, "frd.coef", f"got {d.coef}; must be > 0")
    _check(0 <= c.td_weight <= 1, "sccd.td_weight", f"got {c.td_weight}; must be in [0, 1]")
    for name in ("critic_steps", "pseudo_samples", "distill_epochs"):
        _check(getattr(c, name) >= 1, f"sccd.{name}", f"got {getattr(c, name)}; must be an integer >= 1")
    for name in ("distill_lr", "target_tau"):
        _check(getattr(c, name) > 0, f"sccd.{name}", f"got {getattr(c, name)}; must be > 0")
    _check(c.target_tau <= 1, "sccd.target_tau", f"got {c.target_tau}; must be in (0, 1]")
    _check(c.distill_weight_decay >= 0, "sccd.distill_weight_decay", f"got {c.distill_weight_decay}; must be >= 0")
    _check(0 <= c.late_actor_fraction <= 1, "sccd.late_actor_fraction",
           f"got {c.late_actor_fraction}; must be in [0, 1]")


def local_steps(config: Config) -> int:
    from envs import task_defaults

    return config.local_steps or task_defaults(config.task)[0]


def buffer_capacity(config: Config) -> int:
    """Transitions a client's replay buffer holds: `td3.buffer_size`, capped at the run's env steps."""
    return min(config.td3.buffer_size, config.rounds * local_steps(config))
