"""The registry of methods: each compared method is a frozen configuration of shared parts, and a model
is built from it by looking its family and encoder up in dicts (no per-method code paths).

``ours_no_ta`` and ``dp3_ta`` own no weights: they run ``ours``' and ``dp3``' checkpoints with the
trajectory adaptation switched off and on. ``diff_mpc`` is the model-based baseline: a garment-dynamics
diffusion model in a learned cloud latent (:mod:`policies.diff_mpc`) planned through by CEM
(:mod:`policies.mpc`), re-planning every control step. A method marked unavailable raises
:class:`MethodNotAvailableError` when built, never a stand-in.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from policies.mpc import MPCConfig
from policies.preprocess import POSE_DIM

PROFILES = ("cpu", "field")


class MethodNotAvailableError(RuntimeError):
    pass


@dataclass(frozen=True, kw_only=True)
class EdgeConvConfig:
    k: int = 16
    edge_channels: tuple[int, ...] = (64,)
    proj_channels: int = 128
    out_dim: int = 64

    def __post_init__(self) -> None:
        if self.k < 1:
            raise ValueError(f"k: expected >= 1, got {self.k}")
        if not self.edge_channels or min(self.edge_channels) < 1:
            raise ValueError(f"edge_channels: expected positive widths, got {self.edge_channels}")


@dataclass(frozen=True, kw_only=True)
class PointNetConfig:
    channels: tuple[int, ...] = (64, 128, 256)
    out_dim: int = 64


@dataclass(frozen=True, kw_only=True)
class ImageCNNConfig:
    channels: tuple[int, ...] = (32, 64, 128)
    num_keypoints: int = 32
    groups: int = 8
    out_dim: int = 64

    def __post_init__(self) -> None:
        if any(c % self.groups for c in self.channels):
            raise ValueError(f"channels {self.channels} must be multiples of groups={self.groups}")


# Encoder registry: configuration class <-> name in policies.encoders.ENCODERS.
ENCODER_CONFIGS: dict[str, type] = {
    "edgeconv": EdgeConvConfig,
    "pointnet": PointNetConfig,
    "image_cnn": ImageCNNConfig,
}
ENCODER_MODALITY: dict[str, str] = {"edgeconv": "points", "pointnet": "points", "image_cnn": "image"}
EncoderConfig = EdgeConvConfig | PointNetConfig | ImageCNNConfig


@dataclass(frozen=True, kw_only=True)
class DiffusionConfig:
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    beta_schedule: str = "squaredcos_cap_v2"
    prediction_type: str = "epsilon"
    clip_sample: float | None = 1.0
    eta: float = 0.0
    down_dims: tuple[int, ...] = (64, 128, 256)
    step_embed_dim: int = 64
    kernel_size: int = 5
    n_groups: int = 8

    def __post_init__(self) -> None:
        if not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            raise ValueError(
                f"num_inference_steps: expected 1..{self.num_train_timesteps}, got {self.num_inference_steps}"
            )
        if self.prediction_type not in ("epsilon", "sample"):
            raise ValueError(f"prediction_type: expected 'epsilon' or 'sample', got {self.prediction_type!r}")
        if self.eta < 0:
            raise ValueError(f"eta: expected >= 0, got {self.eta}")


@dataclass(frozen=True, kw_only=True)
class BCRNNConfig:
    hidden: int = 400
    num_layers: int = 2
    num_modes: int = 5
    min_std: float = 1e-4
    seq_length: int = 10
    low_noise_eval: bool = True


@dataclass(frozen=True, kw_only=True)
class DynamicsConfig:
    """Diff-MPC's garment-dynamics model (see policies.diff_mpc)."""

    latent_dim: int = 32
    width: int = 128
    depth: int = 3
    decoder_points: int = 128
    step_embed_dim: int = 32
    w_reconstruction: float = 1.0
    w_signals: float = 1.0
    w_dynamics: float = 1.0

    def __post_init__(self) -> None:
        if min(self.latent_dim, self.width, self.depth, self.decoder_points, self.step_embed_dim) < 1:
            raise ValueError("latent_dim, width, depth, decoder_points and step_embed_dim must be positive")
        if self.step_embed_dim % 2:
            raise ValueError(f"step_embed_dim: expected an even number, got {self.step_embed_dim}")


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    batch_size: int = 64
    lr: float = 1e-4
    weight_decay: float = 1e-6
    warmup_steps: int = 500
    epochs: int = 100
    grad_clip_norm: float | None = None
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    checkpoint_every_epochs: int = 1

    def __post_init__(self) -> None:
        if self.batch_size < 1 or self.epochs < 1 or self.lr <= 0:
            raise ValueError(
                f"batch_size, epochs and lr must be positive: {self.batch_size}, {self.epochs}, {self.lr}"
            )


@dataclass(frozen=True, kw_only=True)
class MethodConfig:
    key: str
    label: str
    family: str  # key of MODEL_BUILDERS
    weights_of: str  # the method whose checkpoint this one runs (itself when it trains its own)
    adaptation: bool  # trajectory adaptation (TA) at run time
    available: bool = True
    unavailable_reason: str = ""
    profile: str = "cpu"
    encoder_name: str = "edgeconv"
    encoder: EncoderConfig = field(default_factory=EdgeConvConfig)
    pose_out: int = 64
    n_obs_steps: int = 1
    horizon: int = 8  # T_p, actions at control_hz
    n_action_steps: int = 4  # T_a
    control_hz: float = 15.0
    num_points: int = 1024
    diffusion: DiffusionConfig | None = field(default_factory=DiffusionConfig)
    bc: BCRNNConfig | None = None
    dynamics: DynamicsConfig | None = None
    mpc: MPCConfig | None = None
    train: TrainConfig = field(default_factory=TrainConfig)
    notes: str = ""

    def __post_init__(self) -> None:
        if self.profile not in PROFILES:
            raise ValueError(f"profile: expected one of {PROFILES}, got {self.profile!r}")
        if self.encoder_name not in ENCODER_CONFIGS:
            raise ValueError(
                f"encoder_name: expected one of {sorted(ENCODER_CONFIGS)}, got {self.encoder_name!r}"
            )
        if not isinstance(self.encoder, ENCODER_CONFIGS[self.encoder_name]):
            raise ValueError(
                f"encoder: expected {ENCODER_CONFIGS[self.encoder_name].__name__} for {self.encoder_name}"
            )
        if not 1 <= self.n_action_steps <= self.horizon:
            raise ValueError(f"n_action_steps: expected 1..horizon={self.horizon}, got {self.n_action_steps}")
        if self.n_obs_steps < 1 or self.control_hz <= 0 or self.num_points < 1:
            raise ValueError("n_obs_steps, control_hz and num_points must be positive")
        if self.available and self.family not in MODEL_FAMILIES:
            raise ValueError(f"family: expected one of {sorted(MODEL_FAMILIES)}, got {self.family!r}")
        if self.family == "diffusion" and self.diffusion is None:
            raise ValueError("diffusion: a diffusion method needs a DiffusionConfig")
        if self.family == "bc_rnn" and (self.bc is None or self.horizon != 1):
            raise ValueError("bc: a bc_rnn method needs a BCRNNConfig and horizon 1")
        if self.family == "diff_mpc":
            if self.diffusion is None or self.dynamics is None or self.mpc is None:
                raise ValueError("diff_mpc: needs DiffusionConfig, DynamicsConfig and MPCConfig")
            if self.encoder_name != "pointnet" or self.n_obs_steps != 1 or self.n_action_steps != 1:
                raise ValueError("diff_mpc: needs the pointnet encoder, T_o = 1 and T_a = 1 (re-planning)")
            if self.horizon != self.mpc.horizon:
                raise ValueError(f"diff_mpc: horizon {self.horizon} != mpc.horizon {self.mpc.horizon}")

    @property
    def modality(self) -> str:
        return ENCODER_MODALITY[self.encoder_name]

    @property
    def owns_weights(self) -> bool:
        return self.weights_of == self.key

    def inference_settings(self) -> dict[str, Any]:
        """Everything run time needs besides weights, recorded verbatim in each checkpoint."""
        out: dict[str, Any] = {
            "horizon_T_p": self.horizon,
            "n_action_steps_T_a": self.n_action_steps,
            "n_obs_steps": self.n_obs_steps,
            "control_hz": self.control_hz,
            "num_points": self.num_points,
            "modality": self.modality,
            "encoder": self.encoder_name,
            "action_repr": "position_m(3)+rot6d(6), robot base frame",
        }
        if isinstance(self.encoder, EdgeConvConfig):
            out["knn_k"] = self.encoder.k
        if self.diffusion is not None and self.family in ("diffusion", "diff_mpc"):
            d = self.diffusion
            out.update(
                sampler="ddim",
                num_train_timesteps=d.num_train_timesteps,
                num_inference_steps=d.num_inference_steps,
                beta_schedule=d.beta_schedule,
                prediction_type=d.prediction_type,
                clip_sample=d.clip_sample,
                eta=d.eta,
            )
        if self.bc is not None and self.family == "bc_rnn":
            out.update(
                rnn_horizon=self.bc.seq_length,
                gmm_modes=self.bc.num_modes,
                low_noise_eval=self.bc.low_noise_eval,
            )
        if self.family == "diff_mpc" and self.mpc is not None and self.dynamics is not None:
            out.update(
                latent_dim=self.dynamics.latent_dim,
                planner="cem",
                **{f"mpc_{k}": v for k, v in dataclasses.asdict(self.mpc).items()},
            )
        return out

    def to_dict(self) -> dict[str, Any]:
        return _to_plain(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MethodConfig:
        data = dict(data)
        data["encoder"] = _build(ENCODER_CONFIGS[data["encoder_name"]], data["encoder"])
        data["diffusion"] = _build(DiffusionConfig, data["diffusion"]) if data.get("diffusion") else None
        data["bc"] = _build(BCRNNConfig, data["bc"]) if data.get("bc") else None
        data["dynamics"] = _build(DynamicsConfig, data["dynamics"]) if data.get("dynamics") else None
        data["mpc"] = _build(MPCConfig, data["mpc"]) if data.get("mpc") else None
        data["train"] = _build(TrainConfig, data["train"])
        return cls(**data)


def _to_plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _to_plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_to_plain(v) for v in value]
    return value


def _build(kind: type, data: dict[str, Any]) -> Any:
    fields = {f.name: f for f in dataclasses.fields(kind)}
    kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items() if k in fields}
    return kind(**kwargs)


# ---------------------------------------------------------------------------------------------- registry

# The families a model can be built from.
MODEL_FAMILIES: dict[str, str] = {
    "diffusion": "build_diffusion",
    "bc_rnn": "build_bc_lstm",
    "diff_mpc": "build_diff_mpc",
}

_OURS = MethodConfig(
    key="ours",
    label="Ours",
    family="diffusion",
    weights_of="ours",
    adaptation=True,
    encoder_name="edgeconv",
    encoder=EdgeConvConfig(k=16, edge_channels=(64,), proj_channels=128, out_dim=64),
    n_obs_steps=1,  # the paper conditions on P_t and e_t only
    notes="EdgeConv (one layer, K=16) + pose MLP -> o_t; 1-D U-Net noise predictor; DDIM.",
)

_DP3 = MethodConfig(
    key="dp3",
    label="DP3",
    family="diffusion",
    weights_of="dp3",
    adaptation=False,
    encoder_name="pointnet",
    encoder=PointNetConfig(channels=(64, 128, 256), out_dim=64),
    n_obs_steps=2,
    # DP3's own settings: two observation steps, x0 ('sample') prediction, cosine schedule, 10 DDIM steps.
    diffusion=DiffusionConfig(prediction_type="sample"),
    notes="DP3 encoder (per-point MLP 64-128-256, LayerNorm, max-pool) + state MLP; T_o = 2; predicts x0.",
)

_DP_IMAGE = MethodConfig(
    key="dp_image",
    label="DP-image",
    family="diffusion",
    weights_of="dp_image",
    adaptation=False,
    encoder_name="image_cnn",
    encoder=ImageCNNConfig(),
    n_obs_steps=2,
    notes="diffusion_policy CNN variant: GroupNorm ResNet from scratch, spatial softmax; T_o = 2; epsilon.",
)

_BC_LSTM = MethodConfig(
    key="bc_lstm",
    label="BC-LSTM",
    family="bc_rnn",
    weights_of="bc_lstm",
    adaptation=False,
    encoder_name="pointnet",
    # DP3's point encoder at half width over 256 points: BC-RNN encodes L = 10 clouds per sample, which at
    # DP3's widths and 512 points costs ~10 s per batch on this 2-core CPU ('field' restores the widths).
    encoder=PointNetConfig(channels=(32, 64, 128), out_dim=64),
    num_points=256,
    horizon=1,
    n_action_steps=1,
    diffusion=None,
    bc=BCRNNConfig(hidden=256),
    train=TrainConfig(batch_size=32, lr=1e-4, warmup_steps=100, epochs=3),
    notes="robomimic BC-RNN-GMM over the same cloud (DP3's point encoder): 2-layer LSTM, 5 modes, L = 10.",
)

METHOD_CONFIGS: dict[str, MethodConfig] = {
    "ours": _OURS,
    "ours_no_ta": dataclasses.replace(_OURS, key="ours_no_ta", label="Ours w/o TA", adaptation=False),
    "dp3": _DP3,
    "dp3_ta": dataclasses.replace(_DP3, key="dp3_ta", label="DP3 + TA", adaptation=True),
    "dp_image": _DP_IMAGE,
    "diff_mpc": MethodConfig(
        key="diff_mpc",
        label="Diff-MPC",
        family="diff_mpc",
        weights_of="diff_mpc",
        adaptation=False,
        encoder_name="pointnet",
        # a lighter DP3 encoder over 256 points: the latent must encode ~100k training clouds on 2 cores
        encoder=PointNetConfig(channels=(32, 64, 128), out_dim=32),
        n_obs_steps=1,
        horizon=3,  # the planning horizon
        n_action_steps=1,  # execute the first planned target, re-plan every control step
        num_points=256,
        diffusion=DiffusionConfig(
            num_train_timesteps=50, num_inference_steps=4, prediction_type="epsilon", clip_sample=6.0
        ),
        dynamics=DynamicsConfig(),
        # 2 CEM iterations x 32 sequences x 3 steps x 4 DDIM steps: 24 denoiser passes per control step
        mpc=MPCConfig(horizon=3, samples=32, iterations=2, elites=6),
        train=TrainConfig(batch_size=64, lr=3e-4, warmup_steps=200, epochs=10),
        notes="Garment-dynamics diffusion in a 32-d learned cloud latent (DP3 encoder, Chamfer decoder, "
        "progress/value/contact heads) + CEM over end-effector increments; re-plans at 15 Hz.",
    ),
    "bc_lstm": _BC_LSTM,
}

# The published sizes, for training on a GPU ('cpu', the default, is what this project trains on 2 cores):
# diffusion_policy's U-Net (256, 512, 1024) with a 128-d step embedding, DP3's (512, 1024, 2048),
# robomimic's 400-unit LSTM. The paper gives no widths for Ours; it takes diffusion_policy's.
_FIELD_SIZES: dict[str, dict[str, Any]] = {
    "ours": {"down_dims": (256, 512, 1024), "step_embed_dim": 128},
    "dp3": {"down_dims": (512, 1024, 2048), "step_embed_dim": 128},
    "dp_image": {"down_dims": (256, 512, 1024), "step_embed_dim": 128},
    "bc_lstm": {"hidden": 400, "channels": (64, 128, 256)},
    "diff_mpc": {"width": 512},  # and the planner's budget unchanged
}


def method_config(key: str, profile: str = "cpu") -> MethodConfig:
    """The registered configuration of ``key`` at ``profile`` ('cpu': the sizes this project trains on a
    2-core CPU; 'field': the published network widths). Variants get their owner's sizes."""
    if key not in METHOD_CONFIGS:
        raise KeyError(f"unknown method {key!r}; expected one of {list(METHOD_CONFIGS)}")
    if profile not in PROFILES:
        raise ValueError(f"profile: expected one of {PROFILES}, got {profile!r}")
    config = METHOD_CONFIGS[key]
    if profile == "cpu" or not config.available:
        return config
    sizes = _FIELD_SIZES[config.weights_of]
    changes: dict[str, Any] = {"profile": profile}
    sizes = dict(sizes)
    if "channels" in sizes:
        changes["encoder"] = dataclasses.replace(config.encoder, channels=sizes.pop("channels"))
    if config.dynamics is not None:
        changes["dynamics"] = dataclasses.replace(config.dynamics, **sizes)
    elif config.diffusion is not None:
        changes["diffusion"] = dataclasses.replace(config.diffusion, **sizes)
    if config.bc is not None:
        changes["bc"] = dataclasses.replace(config.bc, **sizes)
    return dataclasses.replace(config, **changes)


def trainable_methods() -> list[str]:
    """Methods that own weights and can be trained now."""
    return [k for k, c in METHOD_CONFIGS.items() if c.available and c.owns_weights]


# ---------------------------------------------------------------------------------------------- builders


def _obs_encoder(config: MethodConfig, n_obs_steps: int) -> Any:
    from policies.encoders import ObservationEncoder

    return ObservationEncoder(
        encoder=config.encoder_name,
        encoder_kwargs=dataclasses.asdict(config.encoder),
        n_obs_steps=n_obs_steps,
        pose_dim=POSE_DIM,
        pose_out=config.pose_out,
    )


def build_diffusion(config: MethodConfig) -> Any:
    from policies.diffusion import DiffusionPolicyModel

    assert config.diffusion is not None  # checked in MethodConfig.__post_init__
    d = config.diffusion
    return DiffusionPolicyModel(
        obs_encoder=_obs_encoder(config, config.n_obs_steps),
        action_dim=POSE_DIM,
        horizon=config.horizon,
        beta_schedule=d.beta_schedule,
        num_train_timesteps=d.num_train_timesteps,
        num_inference_steps=d.num_inference_steps,
        prediction_type=d.prediction_type,
        clip_sample=d.clip_sample,
        eta=d.eta,
        down_dims=d.down_dims,
        step_embed_dim=d.step_embed_dim,
        kernel_size=d.kernel_size,
        n_groups=d.n_groups,
    )


def build_bc_lstm(config: MethodConfig) -> Any:
    from policies.bc_lstm import BCLSTMModel

    assert config.bc is not None
    b = config.bc
    return BCLSTMModel(
        obs_encoder=_obs_encoder(config, 1),
        action_dim=POSE_DIM,
        hidden=b.hidden,
        num_layers=b.num_layers,
        num_modes=b.num_modes,
        min_std=b.min_std,
        seq_length=b.seq_length,
        low_noise_eval=b.low_noise_eval,
    )


def build_diff_mpc(config: MethodConfig) -> Any:
    from policies.diff_mpc import GarmentDynamicsModel

    assert config.diffusion is not None and config.dynamics is not None
    d, m = config.diffusion, config.dynamics
    return GarmentDynamicsModel(
        encoder_kwargs={"channels": tuple(config.encoder.channels)},  # type: ignore[union-attr]
        pose_dim=POSE_DIM,
        action_dim=POSE_DIM,
        latent_dim=m.latent_dim,
        width=m.width,
        depth=m.depth,
        decoder_points=m.decoder_points,
        step_embed_dim=m.step_embed_dim,
        beta_schedule=d.beta_schedule,
        num_train_timesteps=d.num_train_timesteps,
        num_inference_steps=d.num_inference_steps,
        prediction_type=d.prediction_type,
        clip_sample=d.clip_sample,
        w_reconstruction=m.w_reconstruction,
        w_signals=m.w_signals,
        w_dynamics=m.w_dynamics,
    )


_BUILDERS = {
    "build_diffusion": build_diffusion,
    "build_bc_lstm": build_bc_lstm,
    "build_diff_mpc": build_diff_mpc,
}


def build_model(config: MethodConfig) -> Any:
    """A freshly initialised torch module for ``config`` (seed torch first for reproducible weights)."""
    if not config.available:
        raise MethodNotAvailableError(
            f"{config.key} ({config.label}) is not available yet: {config.unavailable_reason}"
        )
    return _BUILDERS[MODEL_FAMILIES[config.family]](config)
