"""MAPPO for the formation policy, in the paper's three stages: the training loop and its CLI.

Owns :func:`train` (stages, rollouts, the PPO update, keep-best selection, the final weights
file) and the ``policy-train`` CLI (:func:`parse_args`, :func:`main`). Parameter-shared actor,
centralised critic on an agent-specific global state, GAE, clipped PPO, value normalisation,
orthogonal init (in ``autonomy.policy.model``). Its parts: the arguments
(``autonomy.policy.mappo_args``), the pure PPO pieces (``autonomy.policy.ppo``), the
environments and evaluation (``autonomy.policy.mappo_envs``), checkpoints
(``autonomy.policy.mappo_checkpoint``).

Stages (``--stages abc`` runs them in order, each from the previous one's end):

- (a) formation and navigation in the obstacle-free scenario, avoidance output held at 0;
- (b) the avoidance part alone with random static obstacles, the formation part frozen;
- (c) both jointly fine-tuned with obstacles.

Every iteration draws a swarm size from ``n_uavs_min..n_uavs_max`` and a scenario from the
stage's list, so one policy serves all sizes. The default Args are the shipped recipe.

    policy-train --obstacle-source global --out models/policy_semanticbc.pt
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from comms.codec.weights import save_weights
from comms.dataclass_config import cli_from_dataclass

from .avoidance_prior import field_per_row, fit_prior
from .formation_env import FormationEnv
from .mappo_args import Args
from .mappo_checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .mappo_envs import EnvSet, env_config, evaluate_actor
from .model import POLICY_KIND, Actor, Critic, PolicyConfig
from .ppo import ValueNorm, gae, policy_loss, value_loss

__all__ = ["train", "collect_prior_observations", "parse_args", "main"]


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
    if stage == "c" and args.c_freeze:
        parts = {"formation": actor.formation, "obstacle_rows": actor.avoidance, "neighbour_rows": actor.avoidance_nb}
        for name in filter(None, (x.strip() for x in args.c_freeze.split(","))):
            if name not in parts or parts[name] is None:
                raise ValueError(f"--c-freeze: unknown or absent part {name!r}; the parts are {sorted(k for k, v in parts.items() if v is not None)}")
            for p in parts[name].parameters():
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
                        frame=args.frame, separation_gain_per_s=args.separation_gain_per_s)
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
        # what the networks do not depend on may change: the frame, the separation layer, the
        # swarm sizes trained for (the per-row networks see the K nearest, any N)
        free = ("frame", "separation_gain_per_s", "n_uavs_min", "n_uavs_max")
        if {**shipped.cfg.to_dict(), **{k: getattr(pcfg, k) for k in free}} != pcfg.to_dict():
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
    run_dir.mkdir(parents=True, exist_ok=True)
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
    """``policy-train``'s flags: one per :class:`Args` field, its docstring the help (tyro)."""
    return cli_from_dataclass(Args, argv, prog="policy-train", description=__doc__.split("\n")[0])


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
