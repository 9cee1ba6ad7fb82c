"""What a swarm run measured: the mission as the ground truth shows it, the followers' maps
against the world, the agents' own figures, and the summary's human lines."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..perception.matching import match_to_truth
from ..policy.formation_geometry import formation_error

__all__ = ["Mission", "agent_figures", "covered_obstacles", "format_summary", "map_error", "read_agent_summaries"]


@dataclass
class Mission:
    """Follows the ground truth; decides success. Pure: feed it truth rows."""

    target_ne_m: np.ndarray
    spacing_m: float
    success_radius_m: float
    tolerance_m: float
    n_uavs: int
    altitude_m: float
    """The mission clock starts once every UAV is within 0.5 m of this flight altitude."""
    started_s: float | None = None
    success_s: float | None = None
    collisions: list = field(default_factory=list)
    min_separation_m: float = float("inf")
    formation_error_m: list = field(default_factory=list)
    centroid_distance_m: list = field(default_factory=list)
    times_s: list = field(default_factory=list)
    last_row: dict | None = None
    leader_ne_m: list = field(default_factory=list)
    """The leader's (UAV 0) airborne positions: its camera footprint history for the map metric."""
    taken_over: dict = field(default_factory=dict)
    """UAV -> {t_s, mode, by_sysid, by_compid}: vehicles whose mode another system (a ground
    station, not the UAV's own companion) changed. They leave the mission: the formation,
    centroid and separation are the others'; their contacts still count."""

    lost: dict = field(default_factory=dict)
    """UAV -> {uav, t_s}: vehicles lost with their firmware (swarm-launch --kill fwN@S): out of
    the mission like the taken-over ones."""

    def leave(self, uav: int, t_s: float, why: str) -> None:
        """UAV ``uav`` leaves the formation at ``t_s``: 'lost' (its firmware died)."""
        if why != "lost":
            raise ValueError(f"a UAV leaves the mission 'lost' (take-overs come from the truth log), not {why!r}")
        self.lost.setdefault(uav, {"uav": uav, "t_s": round(t_s, 2)})

    def feed(self, row: dict) -> None:
        if self.success_s is not None:
            return  # the mission ended at its success: rows read in the same chunk come after its end
        self.last_row = row
        for i, t_s, mode, sysid, compid in row.get("modes", []):
            if sysid != i + 1 and i not in self.taken_over:  # not its own companion (system id i + 1)
                self.taken_over[i] = {"uav": i, "t_s": t_s, "mode": mode, "by_sysid": sysid, "by_compid": compid}
        pos_all = np.asarray(row["pos_ned_m"])
        keep = np.array([i not in self.taken_over and i not in self.lost for i in range(len(pos_all))])
        pos = pos_all[keep, :2]
        airborne = pos_all[keep, 2] < -(self.altitude_m - 0.5)
        for i in row.get("contacts", []):
            if i not in self.lost:  # a UAV whose firmware died falls where it was: not the swarm's contact
                self.collisions.append({"t_s": row["t_s"], "uav": i})
        if not airborne.all() or not len(pos):
            return
        if self.started_s is None:
            self.started_s = row["t_s"]
        self.leader_ne_m.append(pos_all[0, :2].copy())
        d = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(len(pos)) * 1e9
        self.min_separation_m = min(self.min_separation_m, float(d.min()))
        h, _ = formation_error(pos, self.spacing_m)
        c = float(np.linalg.norm(pos.mean(0) - self.target_ne_m))
        self.times_s.append(row["t_s"])
        self.formation_error_m.append(float(h))
        self.centroid_distance_m.append(c)
        if self.success_s is None and c <= self.success_radius_m and h <= self.tolerance_m:
            self.success_s = row["t_s"]


def covered_obstacles(leader_ne_m: np.ndarray, obstacles_ne: np.ndarray, half_width_m: float,
                      margin_m: float = 0.6) -> np.ndarray:
    """bool [K]: obstacles whose centre came at least ``margin_m`` inside the leader's square
    camera footprint (half width ``half_width_m``, north-up) at some airborne position: the
    ones a follower's map can know (the obstacle map counts a miss from the same margin in)."""
    lead = np.asarray(leader_ne_m, np.float64).reshape(-1, 2)
    if len(lead) == 0 or len(obstacles_ne) == 0:
        return np.zeros(len(obstacles_ne), bool)
    d = np.abs(obstacles_ne[None, :, :] - lead[:, None, :]).max(-1)  # Chebyshev distance [T, K]
    return (d <= half_width_m - margin_m).any(0)


def map_error(agent_files: list[Path], obstacles_ne: np.ndarray, covered: np.ndarray | None = None,
               match_m: float = 0.5) -> dict:
    """Per follower (the leader's own map is left out): its final map against the truth.

    error: mean distance from each track to the nearest true obstacle; precision: tracks
    matched one to one (autonomy.perception.matching, gate ``match_m``) to a true obstacle;
    recall: covered obstacles (``covered``, the leader's footprint history) so matched to a
    track (two tracks on one obstacle count once). A follower that never decoded a payload
    has no map: recall 0. Summaries are over followers; ``map_recall_min`` is the worst
    follower's."""
    errs, counts, recalls, precisions = [], [], [], []
    n_cov = int(covered.sum()) if covered is not None else 0
    for f in agent_files:
        if f.stem == "agent_0":
            continue  # the leader perceives its own camera: not what the broadcast delivered
        last = None
        for line in f.read_text().splitlines():
            if line.startswith('{"t_s"') and '"map": [' in line:
                last = json.loads(line).get("map", last)
        ne = np.array([t["ne_m"] for t in (last or [])]).reshape(-1, 2)
        counts.append(len(ne))
        if len(obstacles_ne) == 0:
            continue
        if len(ne):
            d = np.linalg.norm(ne[:, None] - obstacles_ne[None], axis=-1)
            errs.extend(d.min(1).tolist())
            precisions.append(len(match_to_truth(ne, obstacles_ne, match_m)) / len(ne))
        if n_cov:
            recalls.append(len(match_to_truth(ne, obstacles_ne[covered], match_m)) / n_cov)
    return {"map_error_mean_m": float(np.mean(errs)) if errs else None,
            "map_error_p95_m": float(np.percentile(errs, 95)) if errs else None,
            "map_tracks_mean": float(np.mean(counts)) if counts else None,
            "map_recall_mean": float(np.mean(recalls)) if recalls else None,
            "map_recall_min": float(np.min(recalls)) if recalls else None,
            "map_precision_mean": float(np.mean(precisions)) if precisions else None,
            "map_obstacles_covered": n_cov}


def read_agent_summaries(agent_files: list[Path]) -> dict:
    """Each agent log's final summary record, by file stem."""
    out = {}
    for f in agent_files:
        for line in reversed(f.read_text().splitlines()):
            if line.startswith('{"summary"'):
                out[f.stem] = json.loads(line)["summary"]
                break
    return out


def agent_figures(agent_summaries: dict, n_uavs: int) -> dict:
    """The agents' counters summed (or worst/median) over the swarm."""
    return {
        "payloads_sent": sum(s.get("payloads_sent", 0) for s in agent_summaries.values()),
        "payloads_received": sum(s.get("payloads_received", 0) for s in agent_summaries.values()),
        "payloads_incomplete": sum(s.get("payloads_incomplete", 0) for s in agent_summaries.values()),
        "payloads_undecodable": sum(s.get("payloads_undecodable", 0) for s in agent_summaries.values()),
        "fallback_events": sum(s.get("fallback_events", 0) for s in agent_summaries.values()),
        "fallback_policy_steps": sum(s.get("fallback_policy_steps", 0) for s in agent_summaries.values()),
        "shield_steps": sum(s.get("shield_steps", 0) for s in agent_summaries.values()),
        "state_rate_hz": max([s.get("state_rate_hz", 0) for s in agent_summaries.values()], default=None),
        "radio_bytes_sent": sum(s.get("radio", {}).get("bytes_out", 0) for s in agent_summaries.values()),
        "capture_to_map_ms_median": _median([s.get("capture_to_map_ms_median") for s in agent_summaries.values()]),
        "agent_steps": sum(s.get("steps", 0) for s in agent_summaries.values()),
        "deadline_misses": sum(s.get("deadline_misses", 0) for s in agent_summaries.values()),
        "step_ms_median": _median([s.get("step_ms_median") for s in agent_summaries.values()]),
        "agent_max_rss_mb": max([s.get("max_rss_mb", 0) for s in agent_summaries.values()], default=None),
        "agent_max_uss_mb": max([s.get("uss_mb", 0) for s in agent_summaries.values()], default=None),
        "agent_max_pss_mb": max([s.get("pss_mb", 0) for s in agent_summaries.values()], default=None),
        **_realtime_figures(agent_summaries, n_uavs),
    }


def format_summary(s: dict) -> str:
    """The run summary as a few human lines (the full record is summary.json)."""
    def f(v, unit="", nd=2):
        return "-" if v is None else (f"{v:.{nd}f}{unit}" if isinstance(v, float) else f"{v}{unit}")
    lines = [
        f"result           {s['result']}" + (f" in {f(s['time_to_target_s'], ' s')}" if s.get("time_to_target_s") else ""),
        f"swarm            N={s['n_uavs']} {s['scenario']} seed {s['seed']}, scheme {s['scheme']}, "
        f"{s['channel']} {s['snr_db']:g} dB",
        f"time             {f(s['t_sim_s'], ' s')} simulated in {f(s['wall_s'], ' s')} wall "
        f"({f(s['sim_s_per_wall_s'], 'x')})",
        f"safety           collisions {s['collisions']}, min separation {f(s['min_separation_m'], ' m')}, "
        f"shield active {s.get('shield_steps', 0)} steps",
        f"formation        final error {f(s['formation_error_final_m'], ' m')} (mean {f(s['formation_error_mean_m'], ' m')}), "
        f"closest to target {f(s.get('closest_to_target_m'), ' m')}",
        f"perception       map error {f(s['map_error_mean_m'], ' m', 3)} mean, {f(s['map_tracks_mean'])} tracks per "
        f"follower, recall {f(s.get('map_recall_mean'))} (worst follower {f(s.get('map_recall_min'))}) of "
        f"{s.get('map_obstacles_covered', 0)} obstacles the leader's camera covered",
        f"comms            payloads {s['payloads_sent']} sent / {s['payloads_received']} received "
        f"({s['payloads_incomplete']} incomplete), {s['fallback_events']} fallbacks, radio {s['radio_bytes_sent']} B",
        f"agents           step {f(s['step_ms_median'], ' ms')} median, capture->map "
        f"{f(s['capture_to_map_ms_median'], ' ms')}, max RSS {f(s['agent_max_rss_mb'], ' MB', 0)} "
        f"(unique {f(s.get('agent_max_uss_mb'), ' MB', 0)})",
        f"real time        missed control steps {f(s.get('missed_step_fraction'), '', 3)} worst UAV "
        f"(mean {f(s.get('missed_step_fraction_mean'), '', 3)}), {s.get('agent_processes', '-')} agent processes x "
        f"{s.get('agents_per_process', '-')} UAVs, {f(s.get('rss_mb_per_uav'), ' MB', 0)} unique memory per UAV"
        + (f", lost UAVs {s['lost_uavs']}" if s.get("lost_uavs") else ""),
        *([f"taken over       " + ", ".join(f"UAV {t['uav']} at {f(t['t_s'], ' s', 1)} ({t['mode']}, by system "
                                               f"{t['by_sysid']})" for t in s["taken_over"])] if s.get("taken_over") else []),
        f"run folder       {s['run_dir']}",
    ]
    return "\n".join(lines)


def _realtime_figures(agent_summaries: dict, n_uavs: int) -> dict:
    """The worst UAV's missed control steps (late, merged or skipped over those due), and the
    agent processes' unique memory over N (an agent host's UAVs report one process: counted once)."""
    fr = [s.get("missed_step_fraction") for s in agent_summaries.values()]
    fr = [x for x in fr if x is not None]
    uss = {s.get("pid", name): s.get("uss_mb") for name, s in agent_summaries.items()}
    uss = [x for x in uss.values() if x is not None]
    cpu = {s.get("pid", name): s.get("cpu_s") for name, s in agent_summaries.items()}
    cpu = [x for x in cpu.values() if x is not None]
    # flying: each process's CPU from its first control step to its last, over the steps its UAVs ran
    spans: dict = {}
    for name, s in agent_summaries.items():
        a, b = s.get("process_cpu_first_s"), s.get("process_cpu_last_s")
        if a is None or b is None:
            continue
        lo, hi, n = spans.get(s.get("pid", name), (a, b, 0))
        spans[s.get("pid", name)] = (min(lo, a), max(hi, b), n + s.get("steps", 0))
    fly_cpu, fly_steps = sum(hi - lo for lo, hi, _ in spans.values()), sum(n for *_, n in spans.values())
    return {"missed_step_fraction": max(fr) if fr else None,
            "missed_step_fraction_mean": round(float(np.mean(fr)), 4) if fr else None,
            "missed_steps": sum(s.get("missed_steps", 0) for s in agent_summaries.values()),
            "expected_steps": sum(s.get("expected_steps", 0) for s in agent_summaries.values()),
            "rss_mb_per_uav": round(sum(uss) / n_uavs, 1) if uss and n_uavs else None,
            "agent_memory_mb_total": round(sum(uss), 1) if uss else None,
            "agent_cpu_s_total": round(sum(cpu), 1) if cpu else None,
            "agent_cpu_ms_per_step_flying": round(1000.0 * fly_cpu / fly_steps, 3) if fly_steps else None,
            "step_cpu_ms_median": _median([s.get("step_cpu_ms_median") for s in agent_summaries.values()])}


def _median(xs):
    xs = [x for x in xs if x is not None]
    return round(float(np.median(xs)), 2) if xs else None
