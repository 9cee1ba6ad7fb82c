"""MAPPO for the formation policy, in the paper's three stages; one file, read top to bottom.

Owns: the training arguments (:class:`Args`), the pure pieces that drift (:func:`gae`,
:func:`policy_loss`, :func:`value_loss`, :class:`ValueNorm`), checkpoints, and the training
loop. Parameter-shared actor, centralised critic on an agent-specific global state, GAE,
clipped PPO, value normalisation, orthogonal init (in ``autonomy.policy.model``).

Stages (``--stages abc`` runs them in order, each from the previous one's end):

- (a) formation and navigation in the obstacle-free scenario, avoidance output held at 0;
- (b) the avoidance part alone with random static obstacles, the formation part frozen;
- (c) both jointly fine-tuned with obstacles.

Every iteration draws a swarm size from ``n_uavs_min..n_uavs_max`` and a scenario from the
stage's list, so one policy serves all sizes. The default Args are the shipped recipe.

    policy-train --obstacle-source global --out models/policy_semanticbc.pt
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from comms.codec.weights import save_weights

from .avoidance_prior import field_per_row, fit_prior
from .env_config import EnvConfig, PerceptionErrorModel, RewardConfig
from .formation_env import FormationEnv
from .world_pool import WorldPool
from .model import POLICY_KIND, Actor, Critic, PolicyConfig

__all__ = ["Args", "CheckpointError", "gae", "policy_loss", "value_loss", "ValueNorm", "train", "main",
           "evaluate_actor"]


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


class CheckpointError(RuntimeError):
    """A checkpoint cannot be read or does not fit these Args."""


# ---- pure pieces (oracle-tested) ---------------------------------------------------------

def gae(rewards: torch.Tensor, values: torch.Tensor, dones: torch.Tensor, next_value: torch.Tensor,
        gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimation over a rollout ``[T, E]``.

    ``dones[t]`` = 1 when the episode ended at step t (no bootstrap from t+1); ``next_value``
    ``[E]`` is the value of the observation after the last step. Returns (advantages, returns).
    """
    t_len = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(next_value)
    for t in reversed(range(t_len)):
        v_next = next_value if t == t_len - 1 else values[t + 1]
        keep = 1.0 - dones[t]
        delta = rewards[t] + gamma * v_next * keep - values[t]
        last = delta + gamma * lam * keep * last
        adv[t] = last
    return adv, adv + values


def policy_loss(new_logp: torch.Tensor, old_logp: torch.Tensor, adv: torch.Tensor, clip: float) -> torch.Tensor:
    """Clipped PPO surrogate, to minimise: -mean(min(r A, clip(r, 1-e, 1+e) A)). (The codec's
    trainer has its own copy of these lines, inside a one-step-bandit loss: see
    comms.codec.train.ppo_loss for why the two cores stay apart.)"""
    ratio = (new_logp - old_logp).exp()
    return -torch.min(ratio * adv, ratio.clamp(1 - clip, 1 + clip) * adv).mean()


def value_loss(new_v: torch.Tensor, old_v: torch.Tensor, target: torch.Tensor, clip: float, delta: float) -> torch.Tensor:
    """Clipped Huber value loss (MAPPO): mean(max(huber(v - R), huber(v_clipped - R)))."""
    clipped = old_v + (new_v - old_v).clamp(-clip, clip)
    h = torch.nn.functional.huber_loss
    return torch.max(h(new_v, target, reduction="none", delta=delta), h(clipped, target, reduction="none", delta=delta)).mean()


class ValueNorm:
    """Running mean/std of the value targets (debiased EMA, as MAPPO's ValueNorm)."""

    def __init__(self, beta: float = 0.99):
        self.beta = beta
        self.mean = torch.zeros(())
        self.mean_sq = torch.zeros(())
        self.debias = torch.zeros(())

    def update(self, x: torch.Tensor) -> None:
        b = self.beta
        self.mean = b * self.mean + (1 - b) * x.mean()
        self.mean_sq = b * self.mean_sq + (1 - b) * (x * x).mean()
        self.debias = b * self.debias + (1 - b)

    def stats(self) -> tuple[torch.Tensor, torch.Tensor]:
        d = self.debias.clamp(min=1e-5)
        mean, mean_sq = self.mean / d, self.mean_sq / d
        return mean, (mean_sq - mean * mean).clamp(min=1e-4).sqrt()

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        m, s = self.stats()
        return (x - m) / s

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        m, s = self.stats()
        return x * s + m

    def state_dict(self) -> dict:
        return {"mean": self.mean, "mean_sq": self.mean_sq, "debias": self.debias}

    def load_state_dict(self, d: dict) -> None:
        self.mean, self.mean_sq, self.debias = d["mean"], d["mean_sq"], d["debias"]


# ---- environments --------------------------------------------------------------------------

def env_config(args: Args, scenario: str, n_uavs: int, batch: int, *, train: bool) -> EnvConfig:
    """The one place the training and evaluation environments are configured from Args."""
    cfg = EnvConfig(n_uavs=n_uavs, batch_size=batch, scenario=scenario,
                     obstacle_source=args.obstacle_source if scenario != "empty" else "none",
                     perception_scheme=args.perception_scheme, channel=args.channel, snr_db=args.snr_db,
                     planner=args.planner,
                     sensing_radius_m=args.sensing_radius_m, formation_tolerance_m=args.formation_tolerance_m,
                     perception=PerceptionErrorModel(position_std_m=args.perception_std_m,
                                                     miss_probability=args.perception_miss_probability),
                     reward=RewardConfig(closing_weight=args.closing_weight),
                     end_on_collision=args.end_on_collision_train if train else True, autoreset=train)
    if train:  # the training jitter, or the scenario's own where that is larger
        cfg = dataclasses.replace(cfg, target_jitter_m=max(args.target_jitter_m, cfg.scenario_config.target_jitter_m))
    return cfg


class EnvSet:
    """One persistent batched env per (scenario, N), each sharing its scenario's world pool."""

    def __init__(self, args: Args, rng: np.random.Generator):
        self.args, self.rng = args, rng
        self.pools: dict[str, WorldPool] = {}
        self.envs: dict[tuple[str, int], tuple[FormationEnv, np.ndarray]] = {}

    def get(self, scenario: str, n: int) -> tuple[FormationEnv, np.ndarray]:
        key = (scenario, n)
        if key not in self.envs:
            cfg = env_config(self.args, scenario, n, self.args.num_envs, train=True)
            if scenario not in self.pools:
                self.pools[scenario] = WorldPool(cfg.scenario_config, self.args.world_pool, self.rng)
            env = FormationEnv(cfg, self.rng, pool=self.pools[scenario])
            self.envs[key] = (env, env.reset())
        return self.envs[key]

    def put(self, scenario: str, n: int, env: FormationEnv, obs: np.ndarray) -> None:
        self.envs[(scenario, n)] = (env, obs)


@torch.no_grad()
def evaluate_actor(actor: Actor, args: Args, scenario: str, n_uavs: int, episodes: int, seed: int,
                   *, avoidance_on: bool = True, obstacle_source: str | None = None) -> dict:
    """Deterministic episodes (policy mean) from seeded worlds; success/collision/time/formation."""
    a = args if obstacle_source is None else dataclasses.replace(args, obstacle_source=obstacle_source)
    cfg = env_config(a, scenario, n_uavs, episodes, train=False)
    env = FormationEnv(cfg, np.random.default_rng(seed))
    obs = env.reset()
    success = np.zeros(episodes, bool)
    collision = np.zeros(episodes, bool)
    steps = np.zeros(episodes, np.int64)
    form = np.zeros(episodes)
    done = np.zeros(episodes, bool)
    while not done.all():
        o = torch.from_numpy(obs.reshape(-1, obs.shape[-1]))
        a_cmd = actor.to_accel(actor.mean(o, avoidance_on), o).numpy()
        r = env.step(a_cmd.reshape(episodes, n_uavs, 2).astype(np.float64))
        new = r.done & ~done
        success |= new & r.success
        collision |= new & r.collision
        steps[new] = r.episode_steps[new]
        form[new] = r.formation_error_m[new]
        done |= r.done
        obs = r.obs
    dt = cfg.dt_s
    return {"episodes": int(episodes), "success_rate": float(success.mean()), "collision_rate": float(collision.mean()),
            "time_to_target_s": float(steps[success].mean() * dt) if success.any() else None,
            "final_formation_error_m": float(form.mean())}


# ---- checkpoints ---------------------------------------------------------------------------

def save_checkpoint(path: Path, *, stage: str, iteration: int, actor, critic, opt_a, opt_c, vnorm, rng, gen, args,
                    stage_seconds: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"stage": stage, "iteration": iteration, "actor": actor.state_dict(), "critic": critic.state_dict(),
                "opt_actor": opt_a.state_dict(), "opt_critic": opt_c.state_dict(), "value_norm": vnorm.state_dict(),
                "np_rng": json.dumps(rng.bit_generator.state), "torch_rng": gen.get_state(),
                "args": json.dumps(dataclasses.asdict(args)), "stage_seconds": json.dumps(stage_seconds)}, tmp)
    os.replace(tmp, path)  # never a half-written checkpoint under the real name


def load_checkpoint(path: str) -> dict:
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {path} not found; check --resume/--init-from") from None
    except Exception as e:  # noqa: BLE001 - any unpickling failure means a bad file
        raise CheckpointError(f"checkpoint {path} is corrupt or not a MAPPO checkpoint ({type(e).__name__}: {e}); "
                              "use an earlier checkpoint or restart the stage") from None
    need = {"stage", "iteration", "actor", "critic", "opt_actor", "opt_critic", "value_norm", "np_rng", "torch_rng"}
    if not isinstance(ck, dict) or not need <= set(ck):
        raise CheckpointError(f"checkpoint {path} lacks {sorted(need - set(ck) if isinstance(ck, dict) else need)}; "
                              "it was not written by autonomy.policy.mappo")
    return ck


# ---- training ------------------------------------------------------------------------------

def _stage_setup(stage: str, args: Args, actor: Actor, critic: Critic):
    """Which parameters train in a stage, and with which step size."""
    lr = {"a": args.lr_a, "b": args.lr_b, "c": args.lr_c}[stage]
    for p in actor.formation.parameters():
        p.requires_grad_(stage != "b")  # (b): formation part frozen
    for p in actor.avoidance_parameters():
        p.requires_grad_(stage != "a")  # (a): avoidance output held at zero, nothing to train
    if stage == "c" and args.c_avoidance_lr_scale == 0.0:
        for p in actor.avoidance_parameters():
            p.requires_grad_(False)
    avoid_ids = {id(p) for p in actor.avoidance_parameters()}
    params = [p for p in actor.parameters() if p.requires_grad]
    scale = args.c_avoidance_lr_scale if stage == "c" else 1.0
    groups = [{"params": [p for p in params if (id(p) in avoid_ids) == is_avoid], "lr": lr * (scale if is_avoid else 1.0)}
              for is_avoid in (False, True)]
    opt_a = torch.optim.Adam([g for g in groups if g["params"]], lr=lr, eps=1e-5)
    opt_c = torch.optim.Adam(critic.parameters(), lr=args.critic_lr, eps=1e-5)
    scenarios = (args.scenarios_a if stage == "a" else args.scenarios_bc).split(",")
    return opt_a, opt_c, scenarios, stage != "a"


def _snapshot(actor: Actor, critic: Critic, vnorm: ValueNorm, iteration: int) -> tuple:
    return ({k: v.clone() for k, v in actor.state_dict().items()},
            {k: v.clone() for k, v in critic.state_dict().items()},
            {k: v.clone() for k, v in vnorm.state_dict().items()}, iteration)


def _periodic_eval(actor: Actor, args: Args, stage: str, iteration: int, scenarios: list[str], avoid_on: bool,
                   row: dict) -> float:
    """Deterministic episodes on the same seeded worlds every time (so scores compare across
    iterations), over the stage's scenarios and ``eval_n_uavs``; score = success - collisions."""
    score = 0.0
    sizes = [int(x) for x in args.eval_n_uavs.split(",")]
    if args.eval_scenarios:
        scenarios = args.eval_scenarios.split(",")
    for sc in scenarios:
        for n_eval in sizes:
            m = evaluate_actor(actor, args, sc, n_eval, args.eval_episodes, seed=10_000, avoidance_on=avoid_on)
            row[f"eval_{sc}_n{n_eval}"] = m
            score += (m["success_rate"] - m["collision_rate"]) / (len(scenarios) * len(sizes))
            tqdm.write(f"[stage {stage} it {iteration}] eval {sc} N={n_eval}: success {m['success_rate']:.2f} "
                       f"collision {m['collision_rate']:.2f} formation {m['final_formation_error_m']:.2f} m",
                       file=sys.stderr)
    return score


@torch.no_grad()
def collect_prior_observations(actor: Actor, args: Args, rng: np.random.Generator, *, worlds: int = 16,
                               steps: int = 120) -> torch.Tensor:
    """Observations among obstacles for the avoidance prior: the stage (a) formation part plus
    the analytic field (so the swarm also visits the states round a disc, not only the ones on
    the way into it), with exploration noise, for every stage (b) scenario and N in 4, 8, 12, 16."""
    out = []
    sizes = sorted({max(args.n_uavs_min, min(args.n_uavs_max, n)) for n in (4, 8, 12, 16)})
    for sc in args.scenarios_bc.split(","):
        for n in sizes:
            env = FormationEnv(env_config(args, sc, n, worlds, train=True), rng)
            obs = env.reset()
            for _ in range(steps):
                o = torch.from_numpy(obs.reshape(-1, obs.shape[-1]))
                out.append(o)
                f, _ = actor.parts(o)
                fo, fn = field_per_row(o, actor.obs_cfg)
                v = f + (fo.sum(-2) + fn.sum(-2)) / actor.max_speed
                v = v + 0.3 * torch.from_numpy(rng.standard_normal(v.shape).astype(np.float32))
                obs = env.step(actor.to_accel(v, o).numpy().reshape(worlds, n, 2).astype(np.float64)).obs
    return torch.cat(out)


def train(args: Args, command: str = "") -> dict:
    torch.set_num_threads(1)  # 2 shared cores: one process, one thread
    rng = np.random.default_rng(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    torch.manual_seed(args.seed)  # orthogonal init draws from the default generator
    pcfg = PolicyConfig(n_uavs_min=args.n_uavs_min, n_uavs_max=args.n_uavs_max, avoidance_gated=args.avoidance_gated,
                        action=args.action, avoidance_gain=args.avoidance_gain,
                        avoidance_arch=args.avoidance_arch, formation_bounded=args.formation_bounded,
                        frame=args.frame)
    actor, critic, vnorm = Actor(pcfg), Critic(pcfg), ValueNorm()
    run_dir = Path(args.run_dir)
    stage_seconds: dict[str, float] = {}
    first_stage, start_iter, resume_ck = args.stages[0], 0, None
    if args.resume:
        resume_ck = load_checkpoint(args.resume)
        first_stage, start_iter = resume_ck["stage"], int(resume_ck["iteration"])
        if first_stage not in args.stages:
            raise CheckpointError(f"checkpoint {args.resume} is from stage {first_stage!r}, not in --stages {args.stages!r}")
        stage_seconds = json.loads(resume_ck.get("stage_seconds", "{}"))
    src = resume_ck or (load_checkpoint(args.init_from) if args.init_from else None)
    if src is not None:
        try:
            actor_state = src["actor"]
            if resume_ck is None and src["stage"] == "a":
                # stage (a) holds the avoidance part at zero and never trains it: start from the
                # fresh one, so a stage (a) checkpoint also seeds a different avoidance_arch
                fresh = ("avoidance.", "avoidance_nb.")
                actor_state = {k: v for k, v in actor_state.items() if not k.startswith(fresh)}
                actor_state.update({k: v for k, v in actor.state_dict().items() if k.startswith(fresh)})
            actor.load_state_dict(actor_state)
            critic.load_state_dict(src["critic"])
        except RuntimeError as e:
            raise CheckpointError(f"checkpoint networks do not fit this PolicyConfig ({e})") from None
        vnorm.load_state_dict(src["value_norm"])
    elif args.init_weights:
        from .model import FormationPolicy
        shipped = FormationPolicy.load(args.init_weights)
        if {**shipped.cfg.to_dict(), "frame": pcfg.frame} != pcfg.to_dict():
            raise CheckpointError(f"{args.init_weights}: its PolicyConfig differs from this run's "
                                  "(pass the same --action/--avoidance-* flags)")
        actor.load_state_dict(shipped.actor.state_dict())
    envs = EnvSet(args, rng)
    history: list[dict] = []
    best_iteration: dict[str, int] = {}
    prior_fit: dict = {}
    for stage in args.stages[args.stages.index(first_stage):]:
        opt_a, opt_c, scenarios, avoid_on = _stage_setup(stage, args, actor, critic)
        it0 = 0
        if resume_ck is not None and stage == first_stage:
            opt_a.load_state_dict(resume_ck["opt_actor"])
            opt_c.load_state_dict(resume_ck["opt_critic"])
            rng.bit_generator.state = json.loads(resume_ck["np_rng"])
            gen.set_state(resume_ck["torch_rng"])
            it0 = start_iter
        elif stage == "b":
            with torch.no_grad():
                actor.log_std.fill_(args.stage_b_log_std)
            if args.avoidance_prior_steps > 0:
                prior = fit_prior(actor, collect_prior_observations(actor, args, rng), pcfg.observation,
                                  steps=args.avoidance_prior_steps, seed=args.seed, progress=args.progress)
                prior_fit.update(prior)
                tqdm.write(f"[stage b] avoidance prior fitted on {prior['obstacle_rows']} obstacle and "
                           f"{prior['neighbour_rows']} neighbour rows: RMS {prior['rms_start_m_s']} -> "
                           f"{prior['rms_end_m_s']} m/s", file=sys.stderr)
        n_iters = {"a": args.iters_a, "b": args.iters_b, "c": args.iters_c}[stage]
        t_stage = time.perf_counter()
        bar = tqdm(range(it0, n_iters), desc=f"stage {stage}", disable=not args.progress, file=sys.stderr)
        ep_ret, ep_succ, ep_col = [], [], []
        lr0 = [g["lr"] for g in opt_a.param_groups]
        best_score, best_state = -np.inf, None
        if it0 == 0 and args.keep_best and args.eval_at_start:
            # the stage's starting point competes too: a stage that only makes things worse keeps it
            row0 = {"stage": stage, "iteration": 0}
            best_score = _periodic_eval(actor, args, stage, 0, scenarios, avoid_on, row0)
            best_state = _snapshot(actor, critic, vnorm, 0)
            history.append(row0)
        for it in bar:
            if args.anneal_lr:
                for g, g_lr in zip(opt_a.param_groups, lr0):
                    g["lr"] = g_lr * max(0.1, 1.0 - it / n_iters)
            T = args.num_steps
            parts: list[tuple] = []
            for _ in range(args.groups_per_iter):  # each group: one (scenario, N) rollout
                n = int(rng.integers(args.n_uavs_min, args.n_uavs_max + 1))
                scenario = scenarios[int(rng.integers(len(scenarios)))]
                env, obs = envs.get(scenario, n)
                e = args.num_envs * n  # agents in the rollout
                b_obs = torch.zeros(T, e, pcfg.layout.obs_dim)
                b_state = torch.zeros(T, e, pcfg.state_dim)
                b_act = torch.zeros(T, e, 2)
                b_logp = torch.zeros(T, e)
                b_rew = torch.zeros(T, e)
                b_done = torch.zeros(T, e)
                b_val = torch.zeros(T, e)
                # -- rollout
                with torch.no_grad():
                    for t in range(T):
                        o = torch.from_numpy(obs.reshape(e, -1))
                        s_ = torch.from_numpy(env.global_state().reshape(e, -1))
                        dist = actor.distribution(o, avoid_on)
                        u = dist.mean + dist.stddev * torch.randn(dist.mean.shape, generator=gen)
                        b_obs[t], b_state[t], b_act[t] = o, s_, u
                        b_logp[t] = dist.log_prob(u).sum(-1)
                        b_val[t] = vnorm.denormalize(critic(s_))
                        a_cmd = actor.to_accel(u, o).numpy()  # the sampled u is the action PPO scores
                        r = env.step(a_cmd.reshape(args.num_envs, n, 2).astype(np.float64))
                        b_rew[t] = torch.from_numpy(r.reward.reshape(e)).float()
                        b_done[t] = torch.from_numpy(np.repeat(r.done, n)).float()
                        obs = r.obs
                        if r.done.any():
                            ep_succ += r.success[r.done].tolist()
                            ep_col += r.collision[r.done].tolist()
                    next_v = vnorm.denormalize(critic(torch.from_numpy(env.global_state().reshape(e, -1))))
                envs.put(scenario, n, env, obs)
                adv, ret = gae(b_rew, b_val, b_done, next_v, args.gamma, args.gae_lambda)
                parts.append((b_obs.reshape(T * e, -1), b_state.reshape(T * e, -1), b_act.reshape(T * e, 2),
                              b_logp.reshape(-1), adv.reshape(-1), ret.reshape(-1), b_val.reshape(-1), b_rew))
            ret_all = torch.cat([p_[5] for p_ in parts])
            vnorm.update(ret_all)
            # -- PPO update on the flattened batch (all groups together)
            f_obs, f_state, f_act, f_logp, f_adv = (torch.cat([p_[i] for p_ in parts]) for i in range(5))
            f_ret, f_val = vnorm.normalize(ret_all), vnorm.normalize(torch.cat([p_[6] for p_ in parts]))
            b_rew = torch.cat([p_[7].reshape(-1) for p_ in parts])
            size = len(f_adv)
            mb = size // args.minibatches
            actor_frozen = stage == first_stage and it < args.critic_warmup_iters and resume_ck is None
            for _ in range(args.epochs):
                perm = torch.randperm(size, generator=gen)
                for k in range(args.minibatches):
                    idx = perm[k * mb:(k + 1) * mb]
                    a_mb = f_adv[idx]
                    a_mb = (a_mb - a_mb.mean()) / (a_mb.std() + 1e-8)
                    dist = actor.distribution(f_obs[idx], avoid_on)
                    logp = dist.log_prob(f_act[idx]).sum(-1)
                    loss_pi = policy_loss(logp, f_logp[idx], a_mb, args.clip) - args.entropy_coef * dist.entropy().sum(-1).mean()
                    if not actor_frozen:
                        opt_a.zero_grad()
                        loss_pi.backward()
                        torch.nn.utils.clip_grad_norm_([p for p in actor.parameters() if p.requires_grad], args.max_grad_norm)
                        opt_a.step()
                    loss_v = value_loss(critic(f_state[idx]), f_val[idx], f_ret[idx], args.value_clip, args.huber_delta)
                    opt_c.zero_grad()
                    loss_v.backward()
                    torch.nn.utils.clip_grad_norm_(critic.parameters(), args.max_grad_norm)
                    opt_c.step()
            ep_ret.append(float(b_rew.mean()))
            row = {"stage": stage, "iteration": it + 1, "n_uavs": n, "scenario": scenario,
                   "mean_step_reward": ep_ret[-1],
                   "train_success": float(np.mean(ep_succ[-200:])) if ep_succ else 0.0,
                   "train_collision": float(np.mean(ep_col[-200:])) if ep_col else 0.0,
                   "log_std": float(actor.log_std.detach().mean())}
            bar.set_postfix(r=f"{row['mean_step_reward']:.2f}", succ=f"{row['train_success']:.2f}",
                            col=f"{row['train_collision']:.2f}", N=n)
            if (it + 1) % args.eval_every == 0 or it + 1 == n_iters:
                score = _periodic_eval(actor, args, stage, it + 1, scenarios, avoid_on, row)
                if score > best_score:
                    best_score, best_state = score, _snapshot(actor, critic, vnorm, it + 1)
            history.append(row)
            if (it + 1) % args.checkpoint_every == 0 or it + 1 == n_iters:
                secs = dict(stage_seconds)
                secs[stage] = secs.get(stage, 0.0) + time.perf_counter() - t_stage
                save_checkpoint(run_dir / f"stage_{stage}.ckpt", stage=stage, iteration=it + 1, actor=actor,
                                critic=critic, opt_a=opt_a, opt_c=opt_c, vnorm=vnorm, rng=rng, gen=gen, args=args,
                                stage_seconds=secs)
        stage_seconds[stage] = stage_seconds.get(stage, 0.0) + time.perf_counter() - t_stage
        if args.keep_best and best_state is not None:
            actor.load_state_dict(best_state[0])
            critic.load_state_dict(best_state[1])
            vnorm.load_state_dict(best_state[2])
            best_iteration[stage] = best_state[3]
            tqdm.write(f"[stage {stage}] keeping iteration {best_state[3]} (score {best_score:.2f})", file=sys.stderr)
            save_checkpoint(run_dir / f"stage_{stage}_best.ckpt", stage=stage, iteration=n_iters, actor=actor,
                            critic=critic, opt_a=opt_a, opt_c=opt_c, vnorm=vnorm, rng=rng, gen=gen, args=args,
                            stage_seconds=stage_seconds)
        resume_ck = None
    result = {"stage_seconds": stage_seconds, "best_iteration": best_iteration, "history_tail": history[-5:],
              "avoidance_prior": prior_fit}
    (run_dir / "history.json").write_text(json.dumps(history, indent=1))
    if args.out:
        from .evaluate import evaluate, quality_record
        from .model import FormationPolicy
        config = {"policy": pcfg.to_dict(), "obstacle_source": args.obstacle_source,
                  "env": env_config(args, "sparse", 8, 1, train=False).to_dict()}
        pol = FormationPolicy(pcfg, actor, {"config": config})  # the flight path, before saving
        metrics = {"quality_check": quality_record(pol)}
        for sc in args.scenarios_bc.split(","):
            m = evaluate(pol, scenario=sc, n_uavs=8, episodes=args.final_eval_episodes, seed=123)
            metrics[f"{sc}_n8"] = {k: m[k] for k in ("success_rate", "collision_rate", "time_to_target_s",
                                                          "formation_error_m")}
        man = save_weights(args.out, kind=POLICY_KIND, config=config,
                           state_dicts={"actor": actor.state_dict()}, metrics=metrics,
                           extra_manifest={"seed": args.seed, "command": command or " ".join(sys.argv),
                                           "data_recipe": f"MAPPO stages {args.stages}: a on {args.scenarios_a}, "
                                                          f"b/c on {args.scenarios_bc}, N in {args.n_uavs_min}..{args.n_uavs_max}",
                                           "train_args": dataclasses.asdict(args),
                                           "stage_seconds": stage_seconds, "best_iteration": best_iteration,
                                           "avoidance_prior": prior_fit})
        result["manifest"] = man
    return result


def parse_args(argv: list[str] | None = None) -> Args:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    for f in dataclasses.fields(Args):
        flag = "--" + f.name.replace("_", "-")
        if f.type in ("bool", bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default)
        else:
            typ = {"int": int, "float": float, "str": str}[f.type if isinstance(f.type, str) else f.type.__name__]
            p.add_argument(flag, type=typ, default=f.default)
    return Args(**vars(p.parse_args(argv)))


def main(argv: list[str] | None = None) -> int:
    try:
        args = parse_args(argv)
        res = train(args, command="policy-train " + " ".join(sys.argv[1:] if argv is None else argv))
    except (ValueError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({"stage_seconds": res["stage_seconds"]}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
