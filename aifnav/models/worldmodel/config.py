"""Typed configs of the world models, the feature encoder f and their trainers.

Defaults are the paper's values (Sections III-D, IV-F; DESIGN §6) where it states them; where it is
silent, DreamerV2/V3 practice for categorical RSSMs (KL balancing 0.8, free bits 1 nat, 1 % unimix,
Adam with gradient clipping). Flat configs, so :func:`aifnav.presets.apply_preset` overlays them.

Choices the paper leaves open (all presets):
- encoder head: the (16, 32, 64) stride-(1, 2, 2) CNN ends in a 64×15×20 map; flattening it into the
  128-d embedding would cost 2.5 M weights (10 MB), far more than the whole model's 164,608, so the
  map is average-pooled to 5×5 first (a 64·25 → 128 linear).
- decoder stem: the latent goes through a linear to a 64×3×4 seed and a 5×5 stride-5 transposed
  conv to the 15×20 map the residual blocks work on (a direct linear to C×15×20 would again be
  ~1 M weights); then 8 residual blocks, 2 pixel-shuffle ×2 stages, a 3×3 conv to RGB.
- RSSM variants: GRU deterministic state(s) as in Dreamer; layer widths chosen so the parameter
  ratios to MTRSSM roughly follow Table I (see ``RSSM_LAYERS``).

``cpu`` overlay (each deviation, and why; measured on this 2-core machine, one thread):
- encoder channels (16, 32, 64) → (8, 16, 32), decoder channels 16 → 8 and residual blocks 8 → 4:
  the same model plans, and one decision is 8 candidates × M × N rollouts × 64 steps of
  decode + encode + f inside the 6.4 s a plan lasts; at paper width that is ≈ 2.8 ms a pass
  (DESIGN §6), at cpu width decode 0.40 + encode 0.23 + f 0.09 ≈ 0.7 ms (batch 200, one thread;
  a batched EFE call costs ≈ 0.47 ms a rollout step: 8 × 3 × 3 × 64 steps ≈ 2.2 s), and training
  (forward + backward ≈ 3× per image) must fit ~15–20 min on one core.
- everything else (d^h 32 / τ^h 64, d^l 128 / τ^l 4, s^h 4×4, s^l 8×8, 128-d embedding, both KL
  terms, the d^l prediction, windows 600/100/500, TBPTT 50) is the paper's.
``tiny``: tests only — every part present, a few channels and units.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from aifnav import presets

ModelKind = Literal["mtrssm", "rssm", "rssm2", "rssm3", "rssm-large"]

# Deterministic widths of the RSSM variants (Table I): one GRU layer; two and three stacked GRU
# layers of smaller width; one wide layer. Chosen so that parameter ratios to the MTRSSM core are
# close to the paper's (246k / 229k / 298k / 887k vs 165k).
RSSM_LAYERS: dict[str, tuple[int, ...]] = {
    "rssm": (160,),
    "rssm2": (96, 96),
    "rssm3": (96, 96, 96),
    "rssm-large": (384,),
}


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class WorldModelConfig(_Strict):
    """MTRSSM (Section III-D) and the RSSM ablations (Table I)."""

    kind: ModelKind = "mtrssm"
    image_hw: tuple[int, int] = presets.WORLD_MODEL_HW
    action_dim: int = 2
    # encoder e(o): CNN (16, 32, 64) k3 s(1, 2, 2) p1 → 128-d (Section IV-F)
    enc_channels: tuple[int, ...] = (16, 32, 64)
    enc_strides: tuple[int, ...] = (1, 2, 2)
    enc_pool_hw: tuple[int, int] = (5, 5)
    embed_dim: int = Field(default=128, ge=1)
    # decoder p(o | z^h, z^l): 8 residual blocks + 2 pixel-shuffle layers (Section IV-F)
    dec_channels: int = Field(default=16, ge=1)
    dec_res_blocks: int = Field(default=8, ge=0)
    dec_seed_channels: int = Field(default=64, ge=1)
    # MTRSSM levels (Section IV-F)
    d_h: int = Field(default=32, ge=1)
    tau_h: float = Field(default=64.0, ge=1.0)
    d_l: int = Field(default=128, ge=1)
    tau_l: float = Field(default=4.0, ge=1.0)
    s_h: tuple[int, int] = (4, 4)  # (variables, classes)
    s_l: tuple[int, int] = (8, 8)
    hidden: int = Field(default=128, ge=1)  # width of the prior/posterior/d^l-prediction MLPs
    # RSSM: GRU widths (None → RSSM_LAYERS[kind]); stochastic state like the MTRSSM's lower level
    rssm_layers: tuple[int, ...] | None = None
    # loss L_WM
    beta: float = Field(default=1.0, ge=0.0)
    kl_balance: float = Field(default=0.8, ge=0.0, le=1.0)
    free_nats: float = Field(default=1.0, ge=0.0)
    unimix: float = Field(default=0.01, ge=0.0, lt=1.0)
    dl_pred_weight: float = Field(default=1.0, ge=0.0)
    # options beyond the paper (off here; see action_input.py and overshoot.py)
    action_norm: bool = False  # (v, w) → [−1, 1] at the transition's input
    overshoot: int = Field(default=0, ge=0)  # open-loop depth K of latent overshooting
    overshoot_weight: float = Field(default=1.0, ge=0.0)
    overshoot_recon: float = Field(default=0.0, ge=0.0)  # image term on open-loop states
    overshoot_prior_grad: bool = True  # open-loop terms reach p^l through the ST sample
    feature_head: int = Field(default=0, ge=0)  # out dim of a head predicting f(o_t); 0 = none
    feature_weight: float = Field(default=1.0, ge=0.0)
    extrinsic_source: Literal["decoded", "head"] = "decoded"  # f(decoder(z)) or head(z)
    # control steps (DT each) per model step; trained on `aifnav data stride --k` data
    # (aifnav/data/stride.py); the paper steps at the data rate (1)
    step_stride: int = Field(default=1, ge=1)
    # the bump as a second modality with a preference for not bumping (bump.py); off: the paper
    bump_head: bool = False
    bump_weight: float = Field(default=1.0, ge=0.0)
    bump_preference: float = Field(default=0.01, gt=0.0, lt=1.0)  # p(bump | C)

    @model_validator(mode="after")
    def _check(self):
        if len(self.enc_strides) != len(self.enc_channels):
            raise ValueError(f"enc_strides must have {len(self.enc_channels)} entries like "
                             f"enc_channels, got {self.enc_strides}")
        h, w = self.image_hw
        if h % 20 or w % 20:
            raise ValueError(f"image_hw must be multiples of 20 (two ×2 pixel shuffles after a "
                             f"stride-5 stem), got {self.image_hw}")
        if self.extrinsic_source == "head" and not self.feature_head:
            raise ValueError(f"extrinsic_source 'head' needs feature_head > 0, "
                             f"got {self.feature_head}")
        if self.kind != "mtrssm" and self.rssm_layers is None:
            self.rssm_layers = RSSM_LAYERS[self.kind]
        return self


def world_model_config(kind: str, preset: str = "paper", **overrides) -> WorldModelConfig:
    """The config of model ``kind`` at ``preset``, with field ``overrides`` last."""
    if kind not in RSSM_LAYERS and kind != "mtrssm":
        raise ValueError(f"kind must be one of {['mtrssm', *RSSM_LAYERS]}, got {kind!r}")
    base = WorldModelConfig(kind=kind)
    cfg = presets.apply_preset(base, presets.WORLD_MODEL_PRESETS, preset)
    layers = presets.RSSM_LAYER_PRESETS.get(preset, {}).get(kind)
    if layers is not None:
        cfg = cfg.model_copy(update={"rssm_layers": layers})
    if overrides:
        cfg = WorldModelConfig.model_validate({**cfg.model_dump(), **overrides})
    return cfg


class WorldModelTrainConfig(_Strict):
    """Trainer of L_WM. Windows and TBPTT are the paper's (Section IV-E/F); the rest Dreamer's.

    ``updates`` counts optimizer steps, one per 50-step TBPTT chunk; a sampled 500-step
    sub-window gives 10 chunks with the belief carried (detached) between them. The paper does not
    state batch size, learning rate or duration; ``paper`` uses batch 16, 50,000 updates (≈ 40 M
    image-steps, several GPU-hours at paper width).

    ``cpu``: batch 16 → 8 and 50,000 → 1,100 updates, which fit ~15–20 min on one core (measured
    ≈ 0.85 s an update at cpu width, batch 8 × 50 steps; the cost is linear in batch, images
    dominate, so batch 8 buys twice the updates of batch 16 for the same images); learning rate
    3e-4 → 1e-3 so the ~1,000 updates one core affords converge. ``tiny``: tests.
    """

    batch_size: int = Field(default=16, ge=1)
    seq_len: int = Field(default=500, ge=1)  # WORLD_MODEL_WINDOWS.sample
    tbptt: int = Field(default=50, ge=1)
    updates: int = Field(default=50_000, ge=1)
    lr: float = Field(default=3e-4, gt=0)
    grad_clip: float = Field(default=100.0, gt=0)
    held_out: int = Field(default=1, ge=0)  # last episodes kept for evaluation
    # start from this checkpoint's weights (tensors it lacks, e.g. a new head, start fresh)
    init_checkpoint: str | None = None
    ckpt_every: int = Field(default=200, ge=1)  # updates, rounded up to a whole sub-window
    seed: int = 0
    # options beyond the paper: the transition's input is the command (paper) or the motion
    # achieved by odometry (aifnav/data/motion.py); f checkpoint whose f(o_t) the feature head fits
    action_source: Literal["command", "odometry"] = "command"
    feature_checkpoint: str | None = None

    @model_validator(mode="after")
    def _check(self):
        if self.seq_len % self.tbptt:
            raise ValueError(f"seq_len must be a multiple of tbptt={self.tbptt}, "
                             f"got {self.seq_len}")
        return self


class FeatureConfig(_Strict):
    """Feature encoder f (Section IV-F): CNN (16, 32, 64) k3 s2 p1 + 3-layer MLP, 1,024 hidden.

    Trained so that MSE(f(a), f(b)) (the mean over ``out_dim`` of squared differences, exactly the
    extrinsic term of eq. EFE_sample) approximates the odometric distance (metres, heading folded in
    via ``heading_m_per_rad``) between the poses where a and b were taken.

    ``cpu``: MLP hidden 1,024 → 256 and the 64×8×10 map average-pooled to 4×5 before the MLP; at
    paper size the first layer alone is 5,120 × 1,024 weights (21 MB), and the checkpoint ships in
    the repository; f runs 12,800 times a decision at paper sampling.
    """

    image_hw: tuple[int, int] = presets.WORLD_MODEL_HW
    channels: tuple[int, ...] = (16, 32, 64)
    pool_hw: tuple[int, int] | None = None  # None: flatten the whole map (paper)
    hidden: int = Field(default=1024, ge=1)
    out_dim: int = Field(default=64, ge=1)
    heading_m_per_rad: float = Field(default=0.5, ge=0.0)
    # how two features are compared (``FeatureEncoder.distance``): "mse", the paper's
    # MSE(f(a), f(b)); "l2", the Euclidean norm ‖f(a) − f(b)‖, a true metric, which the
    # "reach" objective needs (its triangle inequality is what stitches trajectories together);
    # "head", a learned distance of the two features (``aifnav train driven``, beyond the paper):
    # the way the robot drove between two views, around the furniture, not the straight line
    distance: Literal["mse", "l2", "head"] = "mse"
    head_hidden: int = Field(default=256, ge=1)  # the "head" distance's MLP width


class FeatureTrainConfig(_Strict):
    """Pairs (a, b) are drawn within one episode, |t_a - t_b| ≤ ``max_gap`` steps: odometry is
    only consistent inside an episode, and a bounded gap bounds its drift while 400 steps (80 s,
    up to ~24 m driven) still spans the whole room, revisits included.

    ``cpu``: 20,000 → 6,000 updates and batch 128 pairs → 64, ~8 min on one core (≈ 70 ms an
    update measured), learning rate 3e-4 → 1e-3 for the shorter schedule.
    """

    batch_size: int = Field(default=128, ge=2)
    updates: int = Field(default=20_000, ge=1)
    lr: float = Field(default=3e-4, gt=0)
    max_gap: int = Field(default=400, ge=1)
    held_out: int = Field(default=1, ge=0)
    eval_pairs: int = Field(default=4000, ge=10)
    ckpt_every: int = Field(default=500, ge=1)
    seed: int = 0
    # "odometry" (paper): the distance regresses odometric pose distance of pairs ≤ max_gap apart.
    # "reach" (an option beyond the paper, #9 item 5): a learned temporal distance. Frames g ≤
    # ``reach_gap`` steps apart on one recorded trajectory are at most g · ``reach_m_per_step``
    # apart (a path the robot drove), while random pairs of frames are pushed apart up to
    # ``reach_cap_m``; the largest metric that the driven paths allow is the shortest driving
    # time between two views, around the furniture, in metres at ``reach_m_per_step``.
    objective: Literal["odometry", "reach"] = "odometry"
    reach_gap: int = Field(default=16, ge=1)
    reach_m_per_step: float = Field(default=0.06, gt=0)  # 0.3 m/s × 0.2 s: top speed
    reach_cap_m: float = Field(default=10.0, gt=0)
    reach_weight: float = Field(default=100.0, gt=0)  # price of a violated path bound


class DrivenTrainConfig(_Strict):
    """The "head" distance of f (``aifnav train driven``): an MLP on two frozen features fit to
    the distance the robot drove between the two frames (``data/driven.py``), pairs of one
    episode: ``near_share`` of them at most ``max_gap`` steps apart (f's own pairs), the rest
    anywhere in the episode (the way across the room, where the straight line and the path part).
    Huber loss in metres; every feature is computed once (f is frozen), so an update is cheap."""

    batch_size: int = Field(default=512, ge=2)
    updates: int = Field(default=3000, ge=1)
    lr: float = Field(default=1e-3, gt=0)
    max_gap: int = Field(default=400, ge=1)
    near_share: float = Field(default=0.5, ge=0.0, le=1.0)
    huber_m: float = Field(default=0.5, gt=0)
    link_m: float = Field(default=0.25, gt=0, le=0.34)  # below the robot's diameter
    held_out: int = Field(default=1, ge=0)
    eval_pairs: int = Field(default=4000, ge=10)
    ckpt_every: int = Field(default=500, ge=1)
    seed: int = 0


class OutcomeConfig(_Strict):
    """The outcome model (``outcome.py``, an option beyond the paper): from the two latest frames
    and a candidate's commands, the preference modalities of each future step — f(o_{t+k}) and
    the bump. Encoder as f's ((16, 32, 64) k3 s2 p1, pooled), on the two frames stacked."""

    image_hw: tuple[int, int] = presets.WORLD_MODEL_HW
    channels: tuple[int, ...] = (16, 32, 64)
    pool_hw: tuple[int, int] = (4, 5)
    hidden: int = Field(default=256, ge=1)  # GRU state
    action_embed: int = Field(default=32, ge=1)
    feature_dim: int = Field(default=64, ge=1)  # f's out_dim
    bump_preference: float = Field(default=0.01, gt=0.0, lt=1.0)  # p(bump | C), as bump.py


class OutcomeTrainConfig(_Strict):
    """Windows of ``horizon`` steps drawn within one episode of each dataset, batch of
    ``batch_size``; targets are f(o) of the recorded frames (precomputed with the feature
    checkpoint) and the recorded bumper flags. ``held_out``: last episodes of each dataset."""

    batch_size: int = Field(default=32, ge=1)
    updates: int = Field(default=6000, ge=1)
    lr: float = Field(default=1e-3, gt=0)
    horizon: int = Field(default=64, ge=1)  # T_F
    bump_weight: float = Field(default=1.0, ge=0.0)
    held_out: int = Field(default=1, ge=0)
    # ``--counterfactual`` data (aifnav collect outcomes): share of each batch, held-out episodes
    counterfactual_fraction: float = Field(default=0.5, ge=0.0, le=1.0)
    counterfactual_held_out: int = Field(default=64, ge=0)
    eval_windows: int = Field(default=256, ge=1)
    ckpt_every: int = Field(default=500, ge=1)
    # the checkpoint kept is the one with the least held-out loss (the training objective on the
    # held-out windows), and training stops after ``patience`` evaluations without a new least
    # (0: never early). Fine-tuning the roaming model on 46k steps of its own use overfit within
    # the default updates (held-out bump AUC 0.84 at 1,000, 0.78 at 4,000: results/nav/own)
    keep_best: bool = True
    patience: int = Field(default=4, ge=0)
    seed: int = 0
