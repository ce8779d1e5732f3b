"""The PPO configuration: one frozen ``PPOConfig`` (Table IV's hyperparameters and the network's),
its checks, and the config of a run (defaults, a continued policy's config, command-line overrides)."""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Optional

from algos import set_networks
from algos.networks import SAVED_BEFORE_FAST_DEFAULTS, NetworkConfig, Networks, make_networks
from newtoncarry.overrides import apply_overrides, replace

POLICY_ARCHS = ("per_robot",) + set_networks.SET_ARCHS


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters (defaults: paper Table IV / rsl_rl)."""

    num_envs: int = 2048
    """Parallel environments W; must equal ``env.num_envs``."""
    num_steps: int = 24
    """Rollout length T per iteration (samples per iteration = T * W)."""
    num_minibatches: int = 4
    """Minibatches per epoch; T * W must be divisible by it (and by it * devices)."""
    update_epochs: int = 5
    """Passes over the rollout batch per iteration."""
    gradient_chunks: int = 1
    """Split each minibatch's gradient into this many equal sequential chunks whose gradients are
    averaged: the same update for less peak memory at large W (the activations of one chunk
    live at a time); 1 = off. Every size's per-device minibatch must divide by it."""
    gamma: float = 0.99
    """Discount factor γ."""
    gae_lambda: float = 0.95
    """GAE λ."""
    clip_eps: float = 0.2
    """PPO ratio clip ε."""
    ratio_per_robot: bool = False
    """Clip one probability ratio per robot (its 16 joints, MAPPO's per-agent ratio) instead of
    one for the team's 16 N: the team's log-ratio is the sum of N robots', about sqrt(N) times as
    wide, so it leaves the clip range sooner (``docs/results/README.md``)."""
    clip_value_loss: bool = True
    """Use the rsl_rl clipped value loss (else plain squared error)."""
    value_clip_eps: float = 0.2
    """Value clip range around the rollout-time value."""
    vf_coef: float = 1.0
    """Value loss coefficient."""
    ent_coef: float = 0.01
    """Entropy bonus coefficient."""
    max_grad_norm: float = 1.0
    """Global gradient-norm clip."""
    learning_rate: float = 1e-3
    """Initial Adam learning rate."""
    desired_kl: Optional[float] = 0.01
    """Target KL for the adaptive LR schedule; ``None`` keeps the LR fixed."""
    lr_factor: float = 1.5
    """Multiplicative LR step of the adaptive schedule."""
    lr_min: float = 1e-5
    """Lower LR bound of the adaptive schedule."""
    lr_max: float = 1e-2
    """Upper LR bound of the adaptive schedule."""
    normalize_advantage: bool = True
    """Normalize advantages per minibatch (global moments across devices)."""
    critic_warmup_iterations: int = 0
    """The first K updates of a run train the critic alone: the actor's gradient is zeroed and the
    adaptive learning rate held (the actor's KL is zero, which would raise it K times); update K + 1
    restarts Adam. Counted by the train state's iteration, so a run from ``--init-from`` starts it
    and a resumed one goes on.
    For a trained actor given a fresh critic, which can unlearn its walking without one
    (``docs/results/README.md``; whether K updates prevent that is unmeasured). 0 = off."""
    network: NetworkConfig = dataclasses.field(default_factory=NetworkConfig)
    """Actor and critic (``NetworkConfig``); ``--ppo-set network.hidden_sizes=256,128``."""
    normalize_obs: bool = True
    """Running mean/std normalization of the observations in ``normalize_keys``."""
    normalize_keys: tuple[str, ...] = ("proprio",)
    """Observations to normalize. Not the height scan: the env already scales it, and on flat
    ground its running std is near zero, so normalizing it amplifies the base's bobbing. The set
    archs read ``proprio``'s values as ``payload`` and ``robots``, so ``"proprio"`` stands for
    those two there, and their per-robot statistics are pooled over the robots."""
    obs_clip: float = 5.0
    """Clip normalized observations to ±obs_clip (in std units)."""

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_flat(cls, **kwargs) -> "PPOConfig":
        """A config from flat keyword arguments, network fields (``hidden_sizes=...``) included."""
        net, kwargs = split_network_settings(kwargs)
        base = kwargs.pop("network", NetworkConfig())
        return cls(network=dataclasses.replace(base, **net), **kwargs)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "PPOConfig":
        """Inverse of ``to_dict`` (JSON turns tuples into lists; unknown keys are an error). Files
        written before ``network`` was its own section keep their flat network fields."""
        tupled = lambda items: {k: tuple(v) if isinstance(v, list) else v for k, v in items}  # noqa: E731
        d = dict(d)
        network = d.pop("network", {})
        flat_network, d = split_network_settings(d)
        unknown = (set(d) - {f.name for f in dataclasses.fields(cls)}) | set(split_network_settings(network)[1])
        if unknown:
            raise ValueError(f"unknown PPOConfig fields: {sorted(unknown)}")
        saved_net = {**SAVED_BEFORE_FAST_DEFAULTS, **flat_network, **network}
        return cls.from_flat(network=NetworkConfig(**tupled(saved_net.items())), **tupled(d.items()))


def split_network_settings(settings: Mapping[str, Any]) -> tuple[dict, dict]:
    """``(network, others)``: the entries of ``settings`` named (by their first dotted part) after a
    ``NetworkConfig`` field, which flat settings may give without their ``network`` section, and the rest."""
    names = {f.name for f in dataclasses.fields(NetworkConfig)}
    network = {k: v for k, v in settings.items() if k.partition(".")[0] in names}
    return network, {k: v for k, v in settings.items() if k not in network}


def make_networks_from_config(config: PPOConfig, action_dim: int) -> Networks:
    """The actor-critic of ``config.network`` for ``action_dim`` (16 N) actions."""
    net = config.network
    sizes = dict(init_log_std=net.init_log_std, hidden_sizes=net.hidden_sizes, latent_dim=net.latent_dim,
                 conv_channels=net.conv_channels, conv_impl=net.conv_impl, matmul_dtype=net.matmul_dtype,
                 cnn_dtype=net.cnn_dtype)
    if net.policy_arch in set_networks.SET_ARCHS:
        return set_networks.make_set_networks(action_dim, net.policy_arch, net.set_mixing, net.set_layers,
                                              net.set_heads, critic_scan=net.critic_scan, **sizes)
    if net.policy_arch != "per_robot":
        raise ValueError(f"policy_arch must be one of {POLICY_ARCHS}, got {net.policy_arch!r}")
    return make_networks(action_dim, encoder_mode=net.encoder_mode, critic_scan=net.critic_scan, **sizes)


def validate_ppo_config(config: PPOConfig, worlds_per_size=None, num_devices: int = 1) -> None:
    """One clear ``ValueError`` for a PPO config that cannot train: a count or rate out of range,
    unknown network options, or (with ``worlds_per_size``, ``{N: W_N}``) a rollout batch
    ``T * W_N`` that does not split into the minibatches over ``num_devices`` and their
    ``gradient_chunks``."""
    c = config
    for name in ("num_envs", "num_steps", "num_minibatches", "update_epochs", "gradient_chunks"):
        if getattr(c, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(c, name)}")
    if c.critic_warmup_iterations < 0:
        raise ValueError(f"critic_warmup_iterations must be >= 0, got {c.critic_warmup_iterations}")
    if not (0.0 < c.gamma <= 1.0 and 0.0 <= c.gae_lambda <= 1.0):
        raise ValueError(f"need 0 < gamma <= 1 and 0 <= gae_lambda <= 1, got {c.gamma}, {c.gae_lambda}")
    for name in ("clip_eps", "value_clip_eps", "max_grad_norm", "learning_rate", "lr_factor", "obs_clip"):
        if not getattr(c, name) > 0.0:
            raise ValueError(f"{name} must be > 0, got {getattr(c, name)}")
    if not 0.0 < c.lr_min <= c.lr_max:
        raise ValueError(f"need 0 < lr_min <= lr_max, got {c.lr_min}, {c.lr_max}")
    if c.desired_kl is not None and not c.desired_kl > 0.0:
        raise ValueError(f"desired_kl must be > 0 (or None for a fixed learning rate), got {c.desired_kl}")
    make_networks_from_config(c, 16)  # the network modules check their own options when built
    for n, worlds in (worlds_per_size or {}).items():
        check_minibatch_split(c.num_steps * worlds, c.num_minibatches, num_devices,
                              f"T*W = {c.num_steps}*{worlds} (team size {n})", c.gradient_chunks)


def check_minibatch_split(count: int, num_minibatches: int, num_devices: int, what: str,
                          gradient_chunks: int = 1) -> None:
    """``ValueError`` unless ``count`` samples split into ``num_minibatches`` minibatches whose
    size is a multiple of ``num_devices``, and each device's share into ``gradient_chunks``."""
    if count % num_minibatches or (count // num_minibatches) % num_devices:
        raise ValueError(f"{what} must split into {num_minibatches} minibatches whose size is a multiple "
                         f"of the {num_devices} devices")
    per_device = count // num_minibatches // num_devices
    if per_device % gradient_chunks:
        raise ValueError(f"{what}: a minibatch of {per_device} samples per device does not split into "
                         f"gradient_chunks={gradient_chunks} equal chunks")


def check_team_sizes(config: PPOConfig, sizes) -> None:
    """One clear ``ValueError`` when ``config``'s networks cannot train on several team sizes."""
    arch = config.network.policy_arch
    if len(tuple(sizes)) > 1 and arch not in set_networks.SET_ARCHS:
        raise ValueError(f"mixed-size training (team sizes {sorted(sizes)}) needs a team-size-agnostic "
                         f"policy_arch {set_networks.SET_ARCHS}; {arch!r} sizes its inputs for one N")


def resolve_ppo_config(envs: int, encoder: str, overrides: Mapping[str, str], base: Optional[PPOConfig] = None
                       ) -> PPOConfig:
    """A run's PPO config: ``base`` (a policy's, when continuing from one) or the defaults with
    this encoder, the env count of this run, then ``overrides`` (dotted paths; network fields may
    be named without their section: ``init_log_std=0``)."""
    base = PPOConfig.from_flat(encoder_mode=encoder) if base is None else base
    network, _ = split_network_settings(overrides)
    overrides = {("network." + k if k in network else k): v for k, v in overrides.items()}
    return apply_overrides(replace(base, num_envs=envs), overrides)
