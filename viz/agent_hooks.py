"""Rerun logging for one agent process (the hooks ``autonomy.flight.agent.Agent`` calls)."""

from __future__ import annotations

import numpy as np

from .rerun_log import RunLogger

__all__ = ["RerunAgentHooks"]


class RerunAgentHooks:
    def __init__(self, logger: RunLogger, *, uav: int, altitude_m: float) -> None:
        self.log, self.uav, self.alt = logger, uav, altitude_m
        # image panels say what they wait for until their first image (cleared by it)
        if uav == 0:
            logger.note("leader/camera", "no frame yet\n(after take-off)")
            logger.note("uav/0/decoded", "no frame yet\n(after take-off)")
        else:
            logger.note(f"uav/{uav}/decoded", "no payload yet\n(after take-off)")
        logger.text(f"uav/{uav}/events", "agent started: waiting for the autopilot, then take-off")

    def step(self, agent, t_s: float, record: dict) -> None:
        self.log.time(t_s)
        i = self.uav
        self.log.scalars(f"policy/{i}/accel", {
            "command_n": record["accel_cmd"][0], "command_e": record["accel_cmd"][1],
            "formation_n": record["formation_part"][0], "formation_e": record["formation_part"][1],
            "avoidance_n": record["avoidance_part"][0], "avoidance_e": record["avoidance_part"][1]})
        self.log.scalars(f"policy/{i}/inputs", {
            "neighbours": record["neighbours"], "obstacles": record["obstacles"],
            "local_sensing": 1.0 if record["source"] == "local" else 0.0})
        if agent.stats.steps % 5 == 0:
            s = agent.stats
            self.log.scalars("comms/radio_bytes_out", {f"uav{i}": agent.radio.stats.bytes_out if agent.radio else 0})
            self.log.scalars("comms/symbols_erased", {f"uav{i}": s.symbols_erased})
            if i == 0:
                self.log.scalars("comms/payloads", {"sent_by_leader": s.payloads_sent})
            else:
                self.log.scalars("comms/payloads", {f"received_uav{i}": s.payloads_received})

    def camera(self, agent, t_s: float, image: np.ndarray, pose=None) -> None:
        self.log.time(t_s)
        footprint = None
        if pose is not None and getattr(agent, "cam_model", None) is not None and pose.down_m <= -0.5:
            from sitl.camera import footprint_corners_ne
            footprint = footprint_corners_ne(agent.cam_model, pose)
        self.log.camera(image, footprint_ne_m=footprint)

    def decoded(self, agent, t_s: float, image: np.ndarray, dets: np.ndarray) -> None:
        self.log.time(t_s)
        self.log.decoded(self.uav, image, dets)

    def obstacle_map(self, agent, t_s: float, tracks: list) -> None:
        self.log.time(t_s)
        self.log.obstacle_map(self.uav, ne_m=np.array([t.ne_m for t in tracks]).reshape(-1, 2),
                              radius_m=np.array([t.radius_m for t in tracks]),
                              cov_ne=np.array([t.cov for t in tracks]).reshape(-1, 2, 2),
                              track_ids=[t.id for t in tracks], altitude_m=self.alt,
                              confidence=np.array([t.confidence for t in tracks]))

    def event(self, agent, t_s: float, text: str, level: str = "INFO") -> None:
        self.log.time(t_s)
        self.log.text(f"uav/{self.uav}/events", text, level="WARN" if level == "WARN" else
                      "ERROR" if level == "ERROR" else "INFO")

    def close(self) -> None:
        self.log.close()
