"""The arguments of one MAPPO run: :class:`Args`, whose defaults are the shipped recipe and
whose fields are ``policy-train``'s flags (:func:`autonomy.policy.mappo.parse_args`); checked
when built.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Args"]


@dataclass(frozen=True)
class Args:
    stages: str = "abc"
    """Stages to run, in order, from a..c (e.g. 'bc' with --init-from a stage-a checkpoint)."""
    obstacle_source: str = "global"
    """Obstacles the actor sees: 'footprint' (SemanticBC-DecAF as it flies: the leader's
    footprint map through measured perception), 'global' (ablation: every obstacle) or
    'local' (DecAF)."""
    perception_scheme: str = "codec_ppo"
    """'footprint' source: whose measured perception (codec_ppo, codec_mse, digital, clean)."""
    channel: str = "awgn"
    snr_db: float = 10.0
    """'footprint' source: the broadcast channel and SNR of training."""
    planner: bool = True
    """The target block points along the planned route round what the UAV knows (autonomy.policy.route)."""
    init_weights: str = ""
    """A policy .pt (e.g. a shipped one) to start the actor from; the critic starts fresh and
    trains alone for critic_warmup_iters first."""
    critic_warmup_iters: int = 0
    """Iterations at the start of the first stage that update only the critic (a fresh critic
    behind a trained actor would otherwise steer the first updates at random)."""
    world_pool: int = 1024
    """Worlds drawn once per training scenario and re-used on reset (a 'lane' world takes ~50 ms)."""
    eval_scenarios: str = ""
    """Scenarios of the periodic evaluation that picks the kept iterate (empty: the stage's)."""
    seed: int = 1
    """Seeds numpy (worlds, noise) and torch (init, sampling)."""
    out: str = ""
    """Where to write the final weights (.pt + manifest); empty: only checkpoints."""
    run_dir: str = "runs/mappo"
    """Checkpoints go here (stage_<s>.ckpt, updated every checkpoint_every iterations)."""
    init_from: str = ""
    """Checkpoint to start the first stage from (its networks; optimiser state is fresh)."""
    resume: str = ""
    """Checkpoint to resume exactly (networks, optimisers, value norm, RNGs, iteration)."""
    iters_a: int = 800
    """PPO iterations of stage (a)."""
    iters_b: int = 300
    """PPO iterations of stage (b)."""
    iters_c: int = 300
    """PPO iterations of stage (c)."""
    scenarios_a: str = "empty,configs/empty_near.toml"
    """Comma-separated scenarios of stage (a) (obstacle free; the near variant practises arrival)."""
    scenarios_bc: str = "sparse,dense"
    """Scenarios of stages (b) and (c): random static obstacles."""
    target_jitter_m: float = 2.0
    """Target jitter in training, or the scenario's own where that is larger (evaluation keeps
    the scenario's)."""
    n_uavs_min: int = 4
    n_uavs_max: int = 16
    """Each iteration draws N uniformly from this range."""
    num_envs: int = 32
    """Parallel worlds per rollout."""
    num_steps: int = 64
    """Rollout length (policy steps) per iteration."""
    groups_per_iter: int = 1
    """Rollouts per iteration, each with its own draw of N and scenario, updated together: an
    update from one swarm size alone pulls the shared policy toward that size (the
    'velocity' stage (a) evaluations swung from 97 % to 0 % at N = 4 between iterations)."""
    lr_a: float = 1e-3
    lr_b: float = 2e-3
    lr_c: float = 3e-4
    """Adam step sizes of the three stages (c fine-tunes, so smaller)."""
    c_avoidance_lr_scale: float = 1.0
    """Step size of the avoidance part in stage (c), relative to lr_c (0 freezes it: stage (c)
    then teaches the formation part to fly among obstacles round a fixed avoidance part)."""
    c_freeze: str = ""
    """Comma-separated parts the stage (c) update leaves as they are: 'formation', 'obstacle_rows'
    (the per-obstacle network), 'neighbour_rows' (the per-neighbour network). Empty: none."""
    critic_lr: float = 1e-3
    gamma: float = 0.9
    """Discount: 10 steps = 1 s = 1 m at full speed, about the look-ahead an obstacle needs (analogue 0.8)."""
    gae_lambda: float = 0.95
    clip: float = 0.2
    value_clip: float = 0.2
    huber_delta: float = 10.0
    epochs: int = 5
    """PPO epochs per iteration (MAPPO uses 15; 5 fits the CPU budget)."""
    minibatches: int = 4
    entropy_coef: float = 0.0
    max_grad_norm: float = 0.5
    stage_b_log_std: float = -1.0
    """Log std at the start of stage (b): stage (a) leaves it small, the new part needs exploration."""
    perception_std_m: float = 0.1
    """Global source: obstacle centre error std (placeholder until perception measures it)."""
    perception_miss_probability: float = 0.02
    formation_tolerance_m: float = 0.6
    """Success needs the Hausdorff formation error at most this (0.75 x the 0.8 m spacing; the
    shipped stage (a) ran with 0.5, where arrivals stalled at 0.5-0.65 m and the success bonus
    was rarely reached)."""
    end_on_collision_train: bool = False
    """Training episodes fly on after a collision (penalised at every step in contact): a crash
    ending the episode would cut the obstacle-field experience short. Evaluation always ends."""
    closing_weight: float = 0.0
    """RewardConfig.closing_weight: per-step penalty on speed toward a near obstacle (0 in the
    shipped recipe)."""
    uav_closing_weight: float = 0.0
    """RewardConfig.uav_closing_weight: the same between UAVs (0 before session 7)."""
    sensing_radius_m: float = 1.5
    """Local source: sensing range (obstacle surface distance)."""
    eval_every: int = 40
    """Evaluate (deterministic) every this many iterations."""
    eval_episodes: int = 32
    checkpoint_every: int = 20
    anneal_lr: bool = True
    """Anneal each stage's step size linearly to 10 % (PPO oscillates at a constant one)."""
    keep_best: bool = True
    """End each stage with its best periodic evaluation (success minus collisions), not its last iterate."""
    avoidance_gated: bool = True
    """Zero the avoidance part when no obstacle is in view (see PolicyConfig.avoidance_gated)."""
    action: str = "accel"
    """What the actor outputs (PolicyConfig.action): 'accel' (the paper's acceleration; the
    shipped recipe) or 'velocity' (a desired velocity through the airframe's velocity loop;
    tried in session 2, see docs/policy.md)."""
    avoidance_gain: float = 4.0
    """Fixed scale on the avoidance head (PolicyConfig.avoidance_gain; 2 is enough for
    'velocity', where it cancels a full-speed formation velocity and pushes back)."""
    avoidance_arch: str = "mlp"
    """PolicyConfig.avoidance_arch: 'mlp' (one network on the whole observation; the shipped
    recipe) or 'per_obstacle' (one network per obstacle row and one per neighbour row, summed)."""
    formation_bounded: bool = False
    """PolicyConfig.formation_bounded: the formation part's norm squashed below the limit."""
    separation_gain_per_s: float = 0.0
    """PolicyConfig.separation_gain_per_s: the action's separation layer (0: off). A
    --init-weights file without it is accepted: its networks start the new action map."""
    frame: str = "ned"
    """PolicyConfig.frame: 'ned' (the networks see north/east) or 'route' (every vector
    turned into the target direction's frame: rotation-equivariant by construction). A
    --init-weights file of the other frame is accepted: its networks start the new one."""
    eval_n_uavs: str = "8"
    """Swarm sizes of the periodic evaluation that picks each stage's kept iterate, e.g.
    '4,8,16' (N = 8 alone, the shipped recipe, kept a 'velocity' stage (a) iterate that
    drifted out of the arena at N = 12 and 16)."""
    eval_at_start: bool = False
    """Evaluate each stage's starting point too, so that keep_best can keep it when the stage
    only makes things worse (off in the shipped recipe)."""
    avoidance_prior_steps: int = 0
    """Stage (b) starts the avoidance part from a regression onto an analytic field
    (autonomy.policy.avoidance_prior) for this many Adam steps (needs --avoidance-arch per_obstacle);
    0 starts it at zero, MAPPO alone (the shipped recipe)."""
    final_eval_episodes: int = 64
    """Episodes per scenario (N = 8) of the evaluation recorded in the weights manifest."""
    progress: bool = True
    """Show a tqdm progress bar."""

    def __post_init__(self) -> None:
        if not self.stages or any(s not in "abc" for s in self.stages) or list(self.stages) != sorted(set(self.stages)):
            raise ValueError(f"--stages must be an ordered subset of 'abc' such as 'abc' or 'bc', got {self.stages!r}")
        if self.obstacle_source not in ("footprint", "global", "local"):
            raise ValueError(f"--obstacle-source must be 'footprint', 'global' or 'local', got {self.obstacle_source!r}")
        if self.critic_warmup_iters < 0:
            raise ValueError("--critic-warmup-iters must be >= 0")
        if not (2 <= self.n_uavs_min <= self.n_uavs_max <= 64):
            raise ValueError("need 2 <= --n-uavs-min <= --n-uavs-max <= 64")
        for n in ("iters_a", "iters_b", "iters_c", "num_envs", "num_steps", "groups_per_iter", "epochs", "minibatches", "eval_episodes",
                  "eval_every", "checkpoint_every", "final_eval_episodes"):
            if n == "iters_c" and self.iters_c == 0 and self.init_weights and self.stages == "c":
                continue  # no update: the --init-weights networks saved with this run's PolicyConfig (a new action layer)
            if getattr(self, n) < 1:
                raise ValueError(f"--{n.replace('_', '-')} must be >= 1")
        try:
            sizes = [int(x) for x in self.eval_n_uavs.split(",")]
        except ValueError:
            sizes = []
        if not sizes or any(not (2 <= n <= 64) for n in sizes):
            raise ValueError(f"--eval-n-uavs must be comma-separated swarm sizes in 2..64, got {self.eval_n_uavs!r}")
        if self.avoidance_prior_steps > 0 and self.avoidance_arch != "per_obstacle":
            raise ValueError("--avoidance-prior-steps needs --avoidance-arch per_obstacle (or set it to 0)")
        if self.out and not self.out.endswith(".pt"):
            raise ValueError(f"--out must end in .pt, got {self.out!r}")
