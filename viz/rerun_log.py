"""Every Rerun call of the project: one :class:`RunLogger` per process, one recording id per run.

Domain code never logs; entry points build a RunLogger and hand plain arrays to it.
Entity paths (ARCHITECTURE.md), all NED metres, timeline ``sim_time`` (seconds):

- ``world/obstacles``, ``world/arena``, ``world/axes`` (north/east arrows), ``world/target``
  (+ ``/formation``: the template laid on the target), ``world/formation`` (the template around
  the swarm's centroid, what the formation error measures against), ``world/uav/<i>``
  (+ ``/trail``, ``/velocity``), ``world/leader_footprint`` (the ground the last frame covered);
- ``leader/camera`` (+ ``/note`` until the first frame), ``uav/<i>/decoded`` (+ ``/detections``,
  ``/note``): the image each UAV perceives from (the leader's own camera for UAV 0);
- ``uav/<i>/obstacle_map`` (tracks; ``/outline``: each track's estimated radius; ``/covariance``:
  2-sigma ellipses), drawn ``MAP_LIFT_M * (i + 1)`` above the flight altitude (the obstacles'
  tops) so that the maps of several UAVs stack instead of hiding each other;
- ``uav/<i>/events``, ``run/events``: text logs;
- ``summary/<name>`` (formation and safety, metres), ``comms/<quantity>/uav<i>`` (one unit per
  quantity), ``policy/<i>/accel/<part>`` (m/s^2) and ``policy/<i>/inputs/<name>`` (counts).

:func:`blueprint` lays these out by explicit paths for a run's N (Rerun's entity-path filters
know only exact paths and a trailing ``/**``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

__all__ = ["APPLICATION_ID", "GROUP_SIZE", "MAP_LIFT_M", "RunLogger", "blueprint", "covariance_ellipse", "map_subset",
           "uav_colour", "uav_groups"]

APPLICATION_ID = "semanticbc_swarm"
MAP_LIFT_M = 0.08
_TRAIL_POINTS = 400
_PALETTE = [[240, 190, 30], [50, 120, 230], [230, 80, 60], [40, 170, 90], [160, 80, 210], [20, 170, 190],
            [230, 120, 190], [120, 120, 40], [110, 70, 40], [90, 90, 90]]


def uav_colour(i: int) -> list[int]:
    """UAV ``i``'s colour (the leader yellow), shared by its point, trail, map and plots."""
    return _PALETTE[i % len(_PALETTE)]


def uav_name(i: int) -> str:
    return "leader" if i == 0 else f"uav {i}"


def uav_label(i: int) -> str:
    """The short label drawn next to UAV ``i`` in the 3-D view (long ones pile up in formation)."""
    return "leader" if i == 0 else str(i)


def _eye(arena_north_m, arena_east_m) -> rrb.EyeControls3D:
    """Look at the arena from the south-west, above: north runs up-right, east down-right."""
    (n0, n1), (e0, e1) = arena_north_m, arena_east_m
    c = np.array([(n0 + n1) / 2, (e0 + e1) / 2, -3.0])
    span = max(n1 - n0, e1 - e0)
    pos = c + np.array([-0.5 * span, -0.22 * span, -0.5 * span])
    return rrb.EyeControls3D(position=pos.tolist(), look_target=c.tolist(), eye_up=[0.0, 0.0, -1.0])


def world_contents(map_uavs: Iterable[int]) -> list[str]:
    """The 3-D world's rules: the truth (under ``/world``) and these UAVs' obstacle maps."""
    return ["+ /world/**"] + [f"+ /uav/{i}/obstacle_map/**" for i in map_uavs]


GROUP_SIZE = 8
"""Above this many UAVs the blueprint groups per-UAV views by this many (tabs "UAVs 0-7", ...)
and the world's first view draws a subset of the maps; up to it the layout is flat."""
DEFAULT_MAP_SUBSET = 4
"""How many UAVs' maps (evenly spaced ids from the leader on) the first world view draws above
``GROUP_SIZE`` UAVs."""


def map_subset(n_uavs: int, k: int = DEFAULT_MAP_SUBSET) -> list[int]:
    """The UAVs whose maps the first world view draws: every UAV up to ``GROUP_SIZE``, else ``k``
    evenly spaced ids from the leader on (N = 64: 0, 16, 32, 48)."""
    if n_uavs <= GROUP_SIZE:
        return list(range(n_uavs))
    return sorted({(j * n_uavs) // k for j in range(k)})


def uav_groups(n_uavs: int, size: int = GROUP_SIZE) -> list[range]:
    """Consecutive ids in groups of ``size`` (the last one shorter)."""
    return [range(a, min(a + size, n_uavs)) for a in range(0, n_uavs, size)]


def _ids(ids) -> str:
    """'0, 16, 32, 48', or '8-15' for a run of consecutive ids."""
    ids = list(ids)
    if len(ids) > 2 and ids == list(range(ids[0], ids[-1] + 1)):
        return f"{ids[0]}-{ids[-1]}"
    return ", ".join(map(str, ids))


def _events_tabs(uavs) -> rrb.Tabs:
    everything = ["+ /run/events"] + [f"+ /uav/{i}/events" for i in uavs]
    return rrb.Tabs(rrb.TextLogView(name=f"events: the run + UAVs {_ids(uavs)}", origin="/", contents=everything),
                    rrb.TextLogView(name="events: warnings and errors only", origin="/", contents=everything,
                                    rows=rrb.archetypes.TextLogRows(filter_by_log_level=["WARN", "ERROR", "CRITICAL"])),
                    name="events")


def _comms_views(uavs, suffix: str = "") -> list:
    """Comms by unit for these UAVs (explicit series: the leader's payloads are 'sent_by_leader')."""
    uavs = list(uavs)
    pay = [f"+ /comms/payloads/{'sent_by_leader' if i == 0 else f'received_uav{i}'}" for i in uavs]
    return [rrb.TimeSeriesView(name=f"radio bytes out{suffix}", origin="/comms/radio_bytes_out",
                               contents=[f"+ /comms/radio_bytes_out/uav{i}" for i in uavs]),
            rrb.TimeSeriesView(name=f"payloads (count){suffix}", origin="/comms/payloads", contents=pay),
            rrb.TimeSeriesView(name=f"erased symbols (count){suffix}", origin="/comms/symbols_erased",
                               contents=[f"+ /comms/symbols_erased/uav{i}" for i in uavs])]


def _policy_view(i: int) -> rrb.Vertical:
    return rrb.Vertical(rrb.TimeSeriesView(name=f"{uav_name(i)}: acceleration parts (m/s²)", origin=f"/policy/{i}/accel"),
                        rrb.TimeSeriesView(name=f"{uav_name(i)}: inputs (count)", origin=f"/policy/{i}/inputs"),
                        name=f"policy {uav_name(i)}", row_shares=[2, 1])


def _image_view(i: int) -> rrb.Spatial2DView:
    return rrb.Spatial2DView(name=f"{uav_name(i)} {'detections' if i == 0 else 'decoded'}", origin=f"/uav/{i}/decoded")


def blueprint(n_uavs: int, *, arena_north_m=None, arena_east_m=None, maps_shown: Iterable[int] | None = None) -> rrb.Blueprint:
    """The layout of a run, every path explicit for its N.

    Left: the world in 3-D (truth, the UAVs' obstacle maps; one tab per UAV's map alone),
    formation & safety, events. Right: the leader's camera, every decoded image with its
    detections, comms by unit, policy parts per UAV.

    Up to ``GROUP_SIZE`` UAVs every per-UAV view is a sibling tab and the first world view
    draws every map. Above it (large swarms, N = 64) no container holds more than about 16
    children: the first world view draws the truth and the maps of ``maps_shown`` (default
    :func:`map_subset`: 0, 16, 32, 48 at N = 64, its name says which); per-UAV views come in
    groups of ``GROUP_SIZE`` ("UAVs 8-15": that group's maps together, then each alone; the
    group's decoded images in a grid; its policy tabs); comms show the subset, then each group;
    events gain a warnings-and-errors tab. Every UAV's paths stay in some view.
    """
    uavs = range(n_uavs)
    eye = _eye(arena_north_m, arena_east_m) if arena_north_m is not None and arena_east_m is not None else None
    alone = [rrb.Spatial3DView(name=f"world: {uav_name(i)}'s map", origin="/", contents=world_contents([i]),
                               eye_controls=eye) for i in uavs]
    if n_uavs <= GROUP_SIZE and maps_shown is None:
        worlds = [rrb.Spatial3DView(name="world: truth + every UAV's map", origin="/",
                                    contents=world_contents(uavs), eye_controls=eye)] + alone
        images = [_image_view(i) for i in uavs]
        images = images[1:] + images[:1]
        comms = [rrb.TimeSeriesView(name="radio bytes out", origin="/comms/radio_bytes_out"),
                 rrb.TimeSeriesView(name="payloads (count)", origin="/comms/payloads"),
                 rrb.TimeSeriesView(name="erased symbols (count)", origin="/comms/symbols_erased")]
        policy = [_policy_view(i) for i in uavs]
        events = rrb.TextLogView(name="events", origin="/",
                                 contents=["+ /run/events"] + [f"+ /uav/{i}/events" for i in uavs])
    else:
        shown = sorted(set(map_subset(n_uavs) if maps_shown is None else maps_shown))
        groups = uav_groups(n_uavs)
        worlds = [rrb.Spatial3DView(name=f"world: truth + maps of UAVs {_ids(shown)}", origin="/",
                                    contents=world_contents(shown), eye_controls=eye)]
        worlds += [rrb.Tabs(rrb.Spatial3DView(name=f"world: maps of UAVs {_ids(g)}", origin="/",
                                              contents=world_contents(g), eye_controls=eye),
                            *[alone[i] for i in g], name=f"maps, UAVs {_ids(g)}") for g in groups]
        images = [rrb.Grid(*[_image_view(i) for i in g], name=f"decoded, UAVs {_ids(g)}") for g in groups]
        comms = _comms_views(shown, f": UAVs {_ids(shown)}")
        comms += [rrb.Horizontal(*_comms_views(g, f": UAVs {_ids(g)}"), name=f"comms, UAVs {_ids(g)}")
                  for g in groups]
        policy = [rrb.Tabs(*[_policy_view(i) for i in g], name=f"policy, UAVs {_ids(g)}") for g in groups]
        events = _events_tabs(uavs)
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Tabs(*worlds, name="world"),
                rrb.Horizontal(rrb.TimeSeriesView(name="formation & safety (m)", origin="/summary"), events,
                               column_shares=[1, 1]),
                row_shares=[3, 1.3]),
            rrb.Vertical(
                rrb.Horizontal(rrb.Spatial2DView(name="leader camera", origin="/leader/camera"),
                               rrb.Tabs(*images, name="decoded images")),
                rrb.Tabs(*comms, name="comms"),
                rrb.Tabs(*policy, name="policy"),
                row_shares=[1.3, 1, 1.2]),
            column_shares=[3, 2]),
        rrb.TimePanel(timeline="sim_time", state="collapsed"),
        collapse_panels=True)


def covariance_ellipse(centre_ne: np.ndarray, cov_ne: np.ndarray, *, sigma: float = 2.0, n: int = 32) -> np.ndarray:
    """Points [n+1, 2] of the ``sigma`` ellipse of a 2-D covariance (closed)."""
    vals, vecs = np.linalg.eigh(0.5 * (cov_ne + cov_ne.T))
    vals = np.maximum(vals, 0.0)
    t = np.linspace(0, 2 * np.pi, n + 1)
    circle = np.stack((np.cos(t), np.sin(t)), axis=-1)
    return centre_ne + sigma * (circle * np.sqrt(vals)) @ vecs.T


def _circle(centre_ne: np.ndarray, radius_m: float, z: float, n: int = 40) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, n + 1)
    return np.column_stack((centre_ne[0] + radius_m * np.cos(t), centre_ne[1] + radius_m * np.sin(t), np.full(n + 1, z)))


class RunLogger:
    """Logs one process's view of a run to ``<path>.rrd`` (and/or a viewer via ``connect``).

    With ``n_uavs`` (the launcher's) the run's blueprint goes into the recording as the active and
    default one: the merged ``run.rrd`` and the per-process files opened together show the
    project's layout. The agents send none, so the merged file holds exactly one.
    """

    def __init__(self, *, recording_id: str, process: str, path: str | Path | None = None,
                 n_uavs: int | None = None, connect: str | None = None,
                 arena_north_m: tuple[float, float] | None = None, arena_east_m: tuple[float, float] | None = None) -> None:
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
        self.process = process
        self.path = Path(path) if path else None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(str(self.path))
        elif connect:
            self.rec.connect_grpc(connect)
        if n_uavs:
            self.rec.send_blueprint(blueprint(n_uavs, arena_north_m=arena_north_m, arena_east_m=arena_east_m),
                                    make_active=True, make_default=True)
        self.rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_DOWN, static=True)  # NED, for world/ and the maps
        self._trails: dict[int, list] = {}
        self._notes: set[str] = set()
        self._mission_seen = {"started": False, "success": False, "collisions": 0}

    def time(self, t_s: float) -> None:
        self.rec.set_time("sim_time", duration=float(t_s))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()

    # ---- notes: a panel says what it waits for until its data starts ---------------------------

    def note(self, image_path: str, text: str, *, size_px: int = 64) -> None:
        """A label in the middle of an image panel, at sim_time 0, cleared by the first image."""
        self.time(0.0)
        self.rec.log(f"{image_path}/note", rr.Points2D([[size_px / 2, size_px / 2]], radii=0.5, labels=[text],
                                                      colors=[[120, 120, 120]], show_labels=True))
        self._notes.add(image_path)

    def _clear_note(self, image_path: str) -> None:
        if image_path in self._notes:
            self.rec.log(f"{image_path}/note", rr.Clear(recursive=False))
            self._notes.discard(image_path)

    # ---- world --------------------------------------------------------------------------------

    def world(self, *, obstacle_ne_m: np.ndarray, obstacle_radius_m: np.ndarray, target_ne_m: np.ndarray,
              altitude_m: float, arena_north_m: tuple[float, float], arena_east_m: tuple[float, float],
              target_template_ne_m: np.ndarray | None = None) -> None:
        z = -altitude_m
        # vertical cylinders from the ground (z = 0) up to the flight altitude: the obstacle maps
        # are drawn just above their tops, where a cylinder's wall cannot hide them
        centres = np.column_stack((obstacle_ne_m, np.full(len(obstacle_ne_m), 0.5 * z)))
        self.rec.log("world/obstacles", rr.Cylinders3D(lengths=np.full(len(centres), altitude_m),
                                                      radii=obstacle_radius_m, centers=centres,
                                                      colors=[150, 70, 50]), static=True)
        self.rec.log("world/target", rr.Points3D([[target_ne_m[0], target_ne_m[1], z]], radii=0.3,
                                                 colors=[40, 200, 60], labels=["target"]), static=True)
        if target_template_ne_m is not None:
            pts = np.column_stack((target_template_ne_m + target_ne_m, np.full(len(target_template_ne_m), z)))
            self.rec.log("world/target/formation", rr.Points3D(pts, radii=0.1, colors=[40, 200, 60, 110]), static=True)
        (n0, n1), (e0, e1) = arena_north_m, arena_east_m
        box = [[n0, e0, 0], [n1, e0, 0], [n1, e1, 0], [n0, e1, 0], [n0, e0, 0]]
        self.rec.log("world/arena", rr.LineStrips3D([box], colors=[120, 120, 120], labels=["arena"]), static=True)
        self.rec.log("world/axes", rr.Arrows3D(origins=[[n0, e0, 0], [n0, e0, 0]], vectors=[[3, 0, 0], [0, 3, 0]],
                                               colors=[[200, 40, 40], [40, 40, 200]], labels=["north", "east"],
                                               radii=0.05), static=True)

    def vehicles(self, pos_ned_m: np.ndarray, vel_ned_m_s: np.ndarray | None = None, *,
                 ids: Iterable[int] | None = None, collided: np.ndarray | None = None) -> None:
        pos = np.asarray(pos_ned_m, np.float64)
        ids = list(range(len(pos))) if ids is None else list(ids)
        for k, i in enumerate(ids):
            colour = [230, 30, 30] if collided is not None and collided[k] else uav_colour(i)
            self.rec.log(f"world/uav/{i}", rr.Points3D([pos[k]], radii=0.22, colors=[colour], labels=[uav_label(i)]))
            trail = self._trails.setdefault(i, [])
            trail.append(pos[k].tolist())
            del trail[:-_TRAIL_POINTS]
            if len(trail) > 1:
                self.rec.log(f"world/uav/{i}/trail", rr.LineStrips3D([trail], colors=[colour], radii=0.03))
            if vel_ned_m_s is not None:
                self.rec.log(f"world/uav/{i}/velocity", rr.Arrows3D(origins=[pos[k]], vectors=[vel_ned_m_s[k]],
                                                                    colors=[colour], radii=0.04))

    def formation(self, template_ne_m: np.ndarray, centre_ne_m: np.ndarray, altitude_m: float) -> None:
        pts = np.column_stack((template_ne_m + centre_ne_m, np.full(len(template_ne_m), -altitude_m)))
        self.rec.log("world/formation", rr.Points3D(pts, radii=0.08, colors=[150, 150, 150, 160]))

    def mission(self, mission) -> None:
        """The mission's numbers and its moments (airborne, contacts, success) from a
        ``autonomy.flight.launcher.Mission`` fed up to now; call it after :meth:`time`."""
        seen = self._mission_seen
        if mission.started_s is not None and not seen["started"]:
            seen["started"] = True
            self.text("run/events", "every UAV at flight altitude: the mission clock starts")
        if len(mission.collisions) > seen["collisions"]:
            for c in mission.collisions[seen["collisions"]:]:
                self.text("run/events", f"contact: {uav_name(c['uav'])} at t={c['t_s']:.1f} s", level="ERROR")
            seen["collisions"] = len(mission.collisions)
        if mission.success_s is not None and not seen["success"]:
            seen["success"] = True
            self.text("run/events", f"success: the swarm is at the target in formation "
                                    f"({mission.success_s - mission.started_s:.1f} s after the start)")
        if mission.formation_error_m:
            self.scalars("summary", {"formation_error_m": mission.formation_error_m[-1],
                                     "centroid_to_target_m": mission.centroid_distance_m[-1],
                                     "min_separation_so_far_m": mission.min_separation_m})

    # ---- perception -----------------------------------------------------------------------------

    def camera(self, image_rgb: np.ndarray, *, footprint_ne_m: np.ndarray | None = None) -> None:
        self._clear_note("leader/camera")
        self.rec.log("leader/camera", rr.Image(image_rgb))
        if footprint_ne_m is not None:
            f = np.asarray(footprint_ne_m, np.float64).reshape(-1, 2)
            ring = np.column_stack((np.vstack((f, f[:1])), np.zeros(len(f) + 1)))
            self.rec.log("world/leader_footprint", rr.LineStrips3D([ring], colors=[uav_colour(0)], radii=0.04,
                                                                   labels=["camera footprint"]))

    def decoded(self, uav: int, image_rgb: np.ndarray, detections_uvrs: np.ndarray | None = None) -> None:
        self._clear_note(f"uav/{uav}/decoded")
        self.rec.log(f"uav/{uav}/decoded", rr.Image(image_rgb))
        d = np.zeros((0, 4)) if detections_uvrs is None else np.asarray(detections_uvrs).reshape(-1, 4)
        self.rec.log(f"uav/{uav}/decoded/detections",
                     rr.Ellipses2D(centers=d[:, :2], half_sizes=np.repeat(d[:, 2:3], 2, axis=1),
                                   labels=[f"{s:.2f}" for s in d[:, 3]], colors=[255, 60, 255], line_radii=0.5))

    def obstacle_map(self, uav: int, *, ne_m: np.ndarray, radius_m: np.ndarray, cov_ne: np.ndarray,
                     track_ids: list[int], altitude_m: float, confidence: np.ndarray) -> None:
        z = -altitude_m - MAP_LIFT_M * (uav + 1)
        base = f"uav/{uav}/obstacle_map"
        if len(ne_m) == 0:
            for path in (base, f"{base}/outline", f"{base}/covariance"):
                self.rec.log(path, rr.Clear(recursive=False))
            return
        colour = uav_colour(uav)
        pts = np.column_stack((ne_m, np.full(len(ne_m), z)))
        self.rec.log(base, rr.Points3D(pts, radii=0.06, colors=[colour], show_labels=False,
                                       labels=[f"{uav_name(uav)} track #{t} ({c:.2f})"
                                               for t, c in zip(track_ids, confidence)]))
        self.rec.log(f"{base}/outline", rr.LineStrips3D([_circle(c, r, z) for c, r in zip(ne_m, radius_m)],
                                                        colors=[colour], radii=0.03))
        ellipses = [np.column_stack((covariance_ellipse(c, P), np.full(33, z))) for c, P in zip(ne_m, cov_ne)]
        self.rec.log(f"{base}/covariance", rr.LineStrips3D(ellipses, colors=[colour], radii=0.015))

    # ---- numbers --------------------------------------------------------------------------------

    def scalars(self, prefix: str, values: dict[str, float]) -> None:
        for k, v in values.items():
            if v is not None and np.isfinite(v):
                self.rec.log(f"{prefix}/{k}", rr.Scalars(float(v)))

    def text(self, path: str, message: str, *, level: str = "INFO") -> None:
        self.rec.log(path, rr.TextLog(message, level=level))
