"""Typed configuration for teacher training (TOML-loadable). One docstring per field."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from physhmr.sim.tomlconfig import merge_into, read_toml


@dataclass
class RewardConfig:
    """PHC's imitation reward (DESIGN.md) plus the power penalty; every weight lives here."""

    w_pos: float = 0.5
    """Weight of exp(-k_pos * mean ||Δp||²) (mean over bodies and xyz)."""
    k_pos: float = 100.0
    w_rot: float = 0.3
    """Weight of exp(-k_rot * mean Δθ²) (Δθ: per-body rotation-difference angle)."""
    k_rot: float = 10.0
    w_vel: float = 0.1
    k_vel: float = 0.1
    w_angvel: float = 0.1
    k_angvel: float = 0.1
    w_power: float = 0.0005
    """Power penalty coefficient: reward -= w_power * Σ|τ·q̇| (PHC)."""


@dataclass
class EnvConfig:
    num_envs: int = 64
    """Humanoids simulated together per rank."""
    nthread: int = 2
    """Native threads for mujoco.batch stepping."""
    episode_steps: int = 300
    """Episode cap in control steps (10 s); reaching it is a time-out (bootstrapped)."""
    termination_distance: float = 0.25
    """Early termination when any body is farther than this from the reference (m)."""
    residual_base: str = "pd_ff"
    """Residual base target: "ref" = reference hinge angle; "pd_ff" = reference + (kd/kp)·q̇_ref
    (the position-actuator form of PD with a velocity reference)."""
    action_scale: float = 0.2
    """Multiplier m on the skeleton's action scale for the residual (target = base + m·scale·a).
    Measured: with the fixed log-std −2.9 and m = 1 the exploration noise alone (0.1–0.17 rad per
    step) topples a standing humanoid in ~19 steps; m = 0.2 keeps it standing (tests/bench)."""
    hard_negative: bool = True
    """Sample clips in proportion to their recent failure rate (PHC's hard-negative mining)."""
    hard_negative_floor: float = 0.05
    """Every clip keeps at least this sampling weight relative to failure rate 1."""
    hard_negative_ema: float = 0.2
    graft_share_max: float = 0.0
    """If > 0, the grafted clips (``run.graft_arms``) together get at most this share of the sampling weight
    (their hard-negative weights scaled down together).  Measured (session 21): uncapped, 200 grafted walks that
    fail often took 58 % of the student's episodes, the gestures' share fell 34 → 16 % and their falls rose
    (runs with a fall 21 → 37 %)."""
    content_weight: dict[str, float] = field(default_factory=dict)
    """Sampling-weight multipliers by content-name prefix (TOML ``content_weight = { "walk-back" = 3.0 }``), on top
    of the hard-negative weights and before the graft cap; a clip matching several prefixes takes the longest
    one's.  Session 25: the student fell in 85 % of the harness's runs on the train split's own backward walks
    (its teacher from the same moving starts: 33 %), the clips hard-negative mining already drew most."""
    curriculum: list[list[str]] = field(default_factory=lambda: [
        ["walk"],
        ["bow", "bye", "byebye", "guide", "respond", "call", "wave", "raise-up"],
        ["run", "dash"],
        ["punch", "kick", "slash", "dance"],
    ])
    """Content-name prefixes unlocked stage by stage (walk → gestures → run/dash → punch/kick/dance)."""
    curriculum_success: float = 0.8
    """Advance a stage when the tracking success on the unlocked clips, each clip weighted equally (1 - the
    mean of the per-clip failure EMAs of the episodes not begun at rest; log column ``curriculum/success``),
    reaches this.  Until session 8 the gate was the success of the episodes as sampled, which hard-negative
    mining holds near 0.55 whatever the policy: the run sat in stage 2 from 34.9 M steps on."""
    curriculum_min_iters: int = 50
    """... and at least this many iterations were spent on the stage."""
    init_noise: float = 0.0
    """Std of Gaussian noise (rad) added to hinge angles at reference-state initialisation."""
    rest_start: float = 0.0
    """Share of episodes that start at the reference pose at rest (zero velocities), lifted clear of the
    floor like a fall reset (``sim.shadow.lifted_root``): the recovery the runtime needs after a reset.
    Measured (session 4): session 3's teacher, started so, ended 91 % of its episodes within 16 ticks."""
    rest_grace_steps: int = 0
    """Control steps after a rest start (or a student runtime-style reset) during which the distance
    termination is off (a fall, ``ShadowSim.fallen``, or divergence still ends the episode): time to catch up
    with the moving reference."""
    rest_termination_distance: float = 0.0
    """Early termination distance (m) of rest-start episodes after their grace (0: ``termination_distance``).
    From rest the humanoid trails a walking reference by ~0.7 m after 0.5 s; at 0.25 m after the grace, an
    episode that walks along ends when one that stands still does (measured: session 5's teacher learned
    to stand), so there is no return for setting off."""
    rest_velocity: float = 0.0
    """Rest starts keep a uniform random share u in [0, this] of the reference's velocities (0: fully at
    rest): a curriculum from reference-state initialisation (u = 1) to the runtime's reset at rest (u = 0),
    where session 5's teacher fell in 93 % of the train walks (``physhmr eval teacher --rest-at 1``)."""
    rest_noise: float = 0.0
    """Std (rad) of Gaussian errors on the hinge angles of a rest start (clipped to the limits): the
    runtime resets to Kin's estimate, measured 0.22 rad RMS off the shown frame's hinges (per-hinge median
    0.10) on the harness's walks (session 5)."""
    rest_root_noise: float = 0.0
    """Std (m) of Gaussian horizontal errors on the root position of a rest start (Kin's root is 0.1-0.25
    m off the reference's)."""
    rest_tilt: float = 0.0
    """Std (rad) of a Gaussian whole-body tilt of a rest start about each horizontal axis, pivoting on its
    lowest point (then lifted clear as always).  Kin's root tilt is 5-7 degrees off the person's (median, on
    the harness's walks, mostly a per-run bias; session 18), and a placement that is right but for such a
    tilt falls as often as Kin's whole pose does; training's rest starts had no rotation error before."""
    rest_balance_speed: float = 0.0
    """Rest starts whose reference root moves slower than this (m/s, horizontally) are tipped over their
    feet after the noise (``sim.shadow.balanced_root``), as the runtime's fall reset does below its
    ``reset_balance_speed`` (0: never)."""
    ref_noise_share: float = 0.0
    """Share of episodes whose reference the policy sees through Kin-like errors (the reward and the
    termination keep the clean reference): what Track's teacher meets in the runtime, where it falls 37
    times on the harness's 16 walks even when started from the reference state (session 6)."""
    ref_noise_root: float = 0.15
    """... std (m) of a horizontal offset of the whole observed reference, drawn once per episode (Kin's
    root is 0.1-0.25 m off)."""
    ref_noise_body: float = 0.02
    """... std (m) of per-tick, per-body jitter on the observed reference body positions."""
    ref_noise_hinge: float = 0.1
    """... std (rad) of per-tick errors on the reference hinges under the residual (the runtime's base is
    Kin's hinges: 0.22 rad RMS off, per-hinge median 0.10)."""
    ref_causal_share: float = 0.0
    """Share of episodes whose policy sees only what a causal runtime has of the reference: instead of the
    true frame t + 1, the frame ``d`` ticks old (t - d, d drawn per episode from ``ref_causal_delay``)
    extrapolated one tick at constant velocity from the frame before it (``runtime.stages.extrapolate`` and
    ``ReferenceState``, exactly Track's input), the residual base from the extrapolated hinges too; the reward
    and the termination keep the true reference.  The 100 M teacher, trained on the true t + 1, falls in 30 %
    of the test walks given its extrapolation (11 % given the true frame)."""
    ref_causal_delay: list[int] = field(default_factory=lambda: [0, 0])
    """[lo, hi] ticks (0 <= lo <= hi <= 5): the age ``d`` of the newest reference frame of a causal episode."""


@dataclass
class PPOConfig:
    horizon: int = 32
    """Control steps per env per iteration."""
    epochs: int = 4
    minibatches: int = 4
    lr: float = 1e-4
    """Initial Adam learning rate; adapted each minibatch toward ``desired_kl`` (rsl_rl's schedule)."""
    desired_kl: float = 0.01
    """Target KL per minibatch for the adaptive learning rate; 0 disables adaptation."""
    lr_min: float = 1e-6
    lr_max: float = 1e-3
    gamma: float = 0.99
    lam: float = 0.95
    clip: float = 0.2
    value_clip: float = 0.2
    value_coef: float = 2.0
    bounds_coef: float = 10.0
    """Penalty on action means outside [-1, 1] (PHC's bounds loss)."""
    grad_clip: float = 50.0
    log_std: float = -2.9
    """Fixed action log-std (PHC)."""
    actor_hidden: list[int] = field(default_factory=lambda: [512, 256])
    critic_hidden: list[int] = field(default_factory=lambda: [512, 256])
    obs_clip: float = 5.0
    """Normalised observations are clipped to ±obs_clip."""
    torch_threads: int = 1
    """Threads for torch while the envs step; 1 because 2 OpenMP threads collapse when the other core is busy
    (measured 4× slower)."""
    update_threads: int = 0
    """Threads for torch during the gradient update, when the envs' threads are idle (0: ``torch_threads``).
    2 on two cores: a [512, 256] actor + critic minibatch of 1536 takes 63-74 ms instead of 113-124 — but only
    with the cores to itself: beside another busy process the update took 12.7 s instead of 1.4 (keep 1 then)."""
    critic_warmup_iters: int = 10
    """Iterations at the start that update only the critic (the policy stays frozen)."""
    batched_values: bool = True
    """Evaluate the critic once on the whole rollout (and its time-outs' terminal states) after it, with the
    update's threads, instead of at every step: the same values (the critic is fixed during a rollout),
    two fewer small forward passes per control step (from session 10; ``false``: per step as before)."""
    critic_bf16: bool = False
    """Run the critic's hidden layers in bfloat16 (``torch.autocast``; its output layer, weights, gradients,
    Adam state and the value targets stay float32): on CPUs with AMX / AVX-512-BF16 its forward + backward is ~3x faster,
    the PPO update ~30 % (from session 11).  The actor stays float32: its log-probabilities at a log-std
    of -2.2 would move by more than the clip range under bf16 rounding.  Off by default (slow on CPUs
    without native bf16: see ``bf16_native``)."""


@dataclass
class RunConfig:
    out_dir: str = "runs/teacher"
    seed: int = 0
    total_steps: int = 100_000_000
    """Planned sample budget (control steps, all ranks)."""
    checkpoint_minutes: float = 5.0
    keep_checkpoints: bool = False
    """The student: every checkpoint save also keeps a slim copy (no optimiser states, ~9 MB) as
    ``<out_dir>/snapshots/<steps>.pt``, for ``physhmr export student --average-from`` (the average of a run's
    later snapshots; session 28: the continuation's last iterate was 1.7 mm worse on the test walks than the
    average of its last ten)."""
    library: str = "data/bandai_lib.npz"
    """MotionLibrary npz (``physhmr motion import``); relative paths resolve against the repo root or CWD."""
    split_file: str = ""
    """test_split.txt; its clips are excluded from training. Empty: $PHYSHMR_SHARED/mocap/bandai-namco/test_split.txt."""
    clip_filter: list[str] = field(default_factory=list)
    """If non-empty, only clips whose content starts with one of these prefixes are used."""
    max_clips: int = 0
    """If > 0, use at most this many clips (smoke tests)."""
    graft_arms: int = 0
    """If > 0, add this many train clips made by :func:`sim.motion.graft_arms`: a train clip whose content
    starts with one of ``graft_bases`` with the arms of one starting with one of ``graft_donors`` (both drawn
    from the train split with the run's seed, the donor from a random frame): walking with raised or waving
    arms, what the test-only "musical" style does and no train walk shows (from session 20)."""
    graft_bases: list[str] = field(default_factory=lambda: ["walk"])
    graft_donors: list[str] = field(default_factory=lambda: ["wave", "raise-up", "bye", "guide", "call", "respond"])
    graft_sides: bool = False
    """Each grafted arm from its own donor and frame (the two arms then combine poses no clip has)."""
    graft_mirror: float = 0.0
    """The chance a grafted arm comes mirrored from its donor's other side (``sim.motion.mirror_arm``): the
    musical walks' left-arm poses lie 31 degrees (RMS over its 4 joints, median frame) from every train
    clip's left arm, 17 from their right arms mirrored."""
    mirror: bool = False
    """Add the mirror image (:func:`sim.motion.mirror_clip`) of every train clip the filters keep (not of the
    grafts): the left side doing what the right side did, turns and one-handed gestures the other way round --
    twice the motion from the same captures (from session 27)."""
    seed_checkpoint: str = "policies/teacher/checkpoint.pt"
    """With --resume and no checkpoint in out_dir: continue from this committed checkpoint (and its
    train_log.csv beside it), so a fresh clone picks the run up where the last session left it."""
    max_iters: int = 0
    """If > 0, stop after this many iterations in this invocation."""
    max_minutes: float = 0.0
    """If > 0, stop (with a checkpoint) after this many minutes of wall time in this invocation."""


@dataclass
class TeacherConfig:
    env: EnvConfig = field(default_factory=EnvConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    run: RunConfig = field(default_factory=RunConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class AMPConfig:
    """The student's adversarial motion prior (``training/amp.py``)."""

    hidden: list[int] = field(default_factory=lambda: [512, 256])
    """Discriminator MLP widths (input: 10 AMP frames of 163)."""
    lr: float = 1e-4
    steps: int = 8
    """Discriminator minibatch steps per iteration."""
    batch: int = 256
    """Real and fake windows per discriminator step (each)."""
    gp_weight: float = 5.0
    """Gradient penalty on real samples (the issue: 5)."""
    replay_size: int = 8192
    """Policy windows kept for the fake half of each batch."""
    grad_clip: float = 50.0
    logit_reg: float = 0.05
    """Penalty on the squared weights of the discriminator's output layer (AMP/ASE's logit
    regularisation): keeps D from saturating at ±1, where the style reward is flat (session 3 measured
    D(real) = +1.00, D(fake) = −1.00 without it). 0 turns it off."""
    weight_decay: float = 1e-4
    """L2 penalty on all discriminator weights (not the biases or the normaliser). 0 turns it off."""


@dataclass
class StudentRewardConfig:
    """R = α1 R_pose + α2 R_amp + α3 R_energy, with the power penalty as its own term."""

    alpha_pose: float = 0.5
    """α1: weight of the imitation terms (``[reward]`` weights, PHC's pos/rot/vel/angvel)."""
    alpha_amp: float = 0.5
    """α2: weight of the AMP style reward (task:disc 0.5:0.5, DESIGN.md)."""
    alpha_energy: float = 1.0
    """α3: weight of R_energy."""
    w_energy: float = 2e-5
    """R_energy = −w_energy · mean over hinges of q̈² (rad/s², control-rate differences)."""


@dataclass
class StudentSettings:
    """Distillation, PPO phases and the student's inputs."""

    teacher_checkpoint: str = "policies/teacher/checkpoint.pt"
    """Teacher checkpoint (config inside: its action scale and residual base are read from it)."""
    encoder: str = "policies/encoder"
    """Encoder bundle folder (encoder.onnx); copied into the exported student bundle."""
    distill: bool = True
    """Distillation loss on (ablation: PPO only = false)."""
    distill_coef: float = 1.0
    """Weight of L_distill = mean over hinges of (student target − teacher target)² (rad²) while distilling."""
    ppo_distill_coef: float = 1000.0
    """Weight of L_distill once PPO runs (L = c·L_distill + L_ppo, paper eq. 6).  The surrogate's gradient
    grows as 1/σ (log-std −5: ×150) while L_distill is ~0.004 rad²: at c = 1 PPO overrode the distilled
    policy (episodes 57 -> 38 steps, RMSE 0.06 -> 0.11 rad in 100 iterations); at 1000 it held the
    distilled policy and raised episode success (0.41 -> 0.50)."""
    ppo: bool = True
    """PPO on R (ablation: distillation only = false)."""
    distill_iters: int = 200
    """Iterations of distillation before the critic warm-up and PPO start (0: PPO from the start)."""
    beta_decay_iters: int = 100
    """β (the probability that the teacher's action is executed) decays linearly 1 → 0 over these."""
    beta_start: float = 1.0
    ppo_lr: float = 2e-5
    """Learning rate once the critic warm-up and PPO start (``ppo.lr`` is the distillation phase's).
    Measured: at 3e-4 the PPO phase wrecked a distilled student within 30 iterations (KL ~50 per
    update, episodes 33 -> 4 steps; runs/ppo_collapse in docs/student.md)."""
    ppo_log_std: float = -2.9
    """Action log-std from the warm-up on (the policy samples from then; ``ppo.log_std`` is the initial value)."""
    explore_in_distill: bool = False
    """Sample the student's Gaussian while distilling (else it acts with its mean: DAgger)."""
    guidance: str = "rays"
    """Global guidance in the observation (``sim.observations.apply_guidance``, paper Table 3): "rays"
    (pixel-as-ray), "root3d" (the runtime's Kin root estimate from the same frames, as a heading-frame
    displacement from the simulated root, in place of the rays), "none" (rays and confidences zeroed)."""
    streams_per_clip: int = 8
    """Synthetic streams (camera + noise seeds) per clip; episodes draw one at random."""
    stream_seed: int = 7
    """Seed of the streams (the encoder's data used 1 and 1001, the benchmark 90210)."""
    max_streams: int = 2048
    """Streams kept in memory (least recently used dropped)."""
    stream_cache: str = "auto"
    """Folder that keeps built streams on disk across runs (``student_streams.StreamDiskCache``; a run
    start otherwise rebuilds its ~2,000 streams, ~25 min with Kin's estimates): "auto" is
    ``stream_cache`` beside the run's folder (runs/stream_cache for runs/student), "" keeps them in
    memory only."""
    stream_delay_ticks: list[int] = field(default_factory=lambda: [1, 2])
    """The training streams' observation delay (ticks, drawn per stream from [lo, hi]; ``synthetic.Noise``):
    the student sees the newest frame <= t - delay while its target is the teacher's for the reference at
    t + 1.  The runtime's real delay is 1-2 ticks; a smaller (or negative: frames ahead of the simulation)
    training delay makes the student act on the frame its target comes from and lag the person by the
    difference at run time (session 14: the teacher given the true next frame falls in 11 % of the test
    walks, given its constant-velocity extrapolation -- what a causal policy has -- in 30 %)."""
    teacher_causal: bool = False
    """The teacher (its distillation targets, and the asymmetric critic's privileged input) sees the causal
    reference of ``env.ref_causal_share`` with the delay of the episode's stream (at least 0): the reference
    frame as old as the student's newest frame, extrapolated one tick -- the same information the student
    has, so its targets are ones a causal policy can follow (for a teacher trained that way)."""
    termination_distance: float = 0.5
    """Early termination distance (m) for the student (the teacher's is env.termination_distance)."""
    runtime_reset: float = 0.0
    """Share of episodes that start where the runtime puts the humanoid: Kin's pose estimate of that tick
    from the episode's stream (the runtime's estimators run causally over it), placed as the runtime
    places it (``runtime.stages``, one implementation): as the moving start / acquisition decides
    (``start_plan``: a walker with ``PipelineConfig.start_velocity`` of Kin's least-squares velocities over
    the last 0.33 s, a standing person at rest tipped over a standing stance) or, a share
    ``runtime_reset_fall_share`` of them, as the fall reset does (``reset_plan``: slower than
    ``reset_balance_speed`` tipped over its feet at rest, else ``reset_velocity`` of Kin's last velocity),
    lifted clear of the floor; ``env.rest_grace_steps`` applies.  The other episodes start by RSI or
    ``env.rest_start``.  Session 16: 87 of the committed student's 104 falls on the harness's walks came 10-50
    ticks after such a placement, while training started from the reference state (RSI) or from the
    reference pose with Gaussian errors (``env.rest_noise``).  Kin over a 300-frame stream costs ~0.6-1.1 s
    (session 4's Kin: ~6 s); the streams are built with it on first use."""
    runtime_reset_fall_share: float = 0.5
    """Of the ``runtime_reset`` episodes, the share placed as a fall reset (the others as a start)."""
    adam_warmup_iters: int = 0
    """On a resume from a checkpoint without the optimisers' states (the committed slim one), the first
    this many iterations update Adam's moments with learning rate 0 (the policy's, the critic's and the
    discriminator's weights stay put): a fresh Adam's first steps are ~lr per weight in the sign of one
    noisy gradient, where the trained run's moments had averaged ~1,000 of them.  0: restart at once."""
    ppo_lr_anneal: list[int] = field(default_factory=list)
    """[from_steps, to_steps]: ``ppo_lr`` held until from_steps, then lowered linearly to ``ppo_lr_final`` at
    to_steps and held there (``ppo_lr_at``); empty: ``ppo_lr`` throughout.  PPO's fixed learning rate leaves a
    run's checkpoints scattered about its mean (session 28: their average beat the last by 1.7 mm of walk
    MPJPE); an anneal settles the iterate where averaging only reads it off."""
    ppo_lr_final: float = 0.0
    """Learning rate at the end of ``ppo_lr_anneal``."""
    prefail_ticks: int = 30
    """A visited state is *pre-failure* when its episode ends in a failure (``ImitationEnv``'s termination:
    a fall or the body ``termination_distance`` off the reference) within this many control ticks of it
    (``steps_to_failure``; decided one rollout late, so at most ``ppo.horizon``; the rollout before a resume is not
    checkpointed, so its states go unlabelled).  The log's
    ``distill/rmse_prefail_rad`` and ``distill/prefail_share``; the states ``replay_size`` keeps."""
    replay_size: int = 0
    """Distillation replay (``DistillReplay``): keep up to this many (student observation, teacher target)
    pairs of earlier rollouts -- the pre-failure states (``prefail_ticks``), or every visited state with
    ``replay_all_states`` (DAgger's aggregated data set, bounded) -- and add, in each minibatch of the
    update, ``replay_coef`` x the distillation loss on as many of them drawn at random.  The teacher is fixed,
    so a stored target stays the right label for its state.  On-policy only, the states that precede a
    fall are ~1-5 % of each rollout's and are forgotten by the next; 0: off."""
    replay_all_states: bool = False
    """With ``replay_size``: keep every visited state, not only the pre-failure ones."""
    replay_coef: float = 0.5
    """Weight of the replayed states' distillation loss relative to the rollout's own (both times the
    phase's distillation coefficient)."""
    widen_actor: bool = False
    """On a resume from a checkpoint whose actor is narrower than ``ppo.actor_hidden`` (the same depth): widen
    it so that it computes the same actions (``ppo.widen_mlp_state``: the new units' outgoing weights start at
    zero) and go on training the wider actor; Adam restarts as from a slim checkpoint (``adam_warmup_iters``).
    The capacity test of session 31: is the student's error near a failure its actor's size?  False: a
    checkpoint of another shape is an error naming both."""


@dataclass
class StudentConfig:
    env: EnvConfig = field(default_factory=EnvConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    run: RunConfig = field(default_factory=lambda: RunConfig(out_dir="runs/student", total_steps=20_000_000,
                                                             seed_checkpoint="policies/default/checkpoint.pt"))
    student: StudentSettings = field(default_factory=StudentSettings)
    weights: StudentRewardConfig = field(default_factory=StudentRewardConfig)
    amp: AMPConfig = field(default_factory=AMPConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def parse_overrides(items: list[str]) -> dict:
    """``["run.max_iters=10", ...]`` (values parsed as JSON, else kept as strings) -> nested dict."""
    import json
    out: dict = {}
    for item in items:
        key, eq, val = item.partition("=")
        sec, _, fld = key.partition(".")
        if not fld or not eq:
            raise ValueError(f"--set {item!r}: expected SECTION.KEY=VALUE")
        try:
            v = json.loads(val)
        except json.JSONDecodeError:
            v = val
        out.setdefault(sec, {})[fld] = v
    return out


def _merge_file(cfg, p: Path, seen: list[Path]) -> None:
    """Merge TOML file ``p`` into ``cfg``; a top-level ``base = "other.toml"`` (relative to ``p``) is
    merged first, so variants (the ablations) state only what they change."""
    if not p.is_file():
        raise FileNotFoundError(f"config file not found: {p}" + (f" (base of {seen[-1]})" if seen else ""))
    if p.resolve() in seen:
        raise ValueError(f"{p}: circular 'base' chain: {' -> '.join(map(str, seen))}")
    data = read_toml(p)
    base = data.pop("base", None)
    if base is not None:
        if not isinstance(base, str):
            raise ValueError(f"{p}: 'base' must be a file name, got {base!r}")
        _merge_file(cfg, p.parent / base, seen + [p.resolve()])
    merge_into(cfg, data, str(p))


def load_config(path: str | Path | None = None, overrides: dict | None = None, cls=TeacherConfig):
    """``cls`` (TeacherConfig or StudentConfig) from TOML, then ``--set`` overrides; unknown keys fail."""
    cfg = cls()
    if path is not None:
        _merge_file(cfg, Path(path), [])
    if overrides:
        merge_into(cfg, overrides, "overrides")
    return cfg
