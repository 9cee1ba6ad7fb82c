"""autonomy.flight: what runs on each UAV in flight, and the launcher that starts a swarm of them.
The agent (camera sources, autopilot link, mission, control step, CLI), the collision shield, local sensing.

Names are loaded on first use (PEP 562), so ``import autonomy.flight`` does not pull in torch.
"""

from comms.lazy import lazy_exports

_EXPORTS = {
    "autonomy.flight.sensing": ["discs_from_ranges", "ranges_from_obstacle_distance"],
    "autonomy.flight.safety": ["ShieldConfig", "shield_acceleration"],
    "autonomy.flight.config": ["AgentConfig", "AgentError", "NullHooks", "resolve_model_path"],
    "autonomy.flight.camera": ["Frame", "MavlinkCamera", "FolderCamera", "VideoCamera", "make_camera"],
    "autonomy.flight.autopilot": ["AutopilotLink"],
    "autonomy.flight.agent": ["Agent", "AgentStats"],
    "autonomy.flight.launcher": ["LaunchConfig", "Mission", "launch"],
}
__all__, __getattr__, __dir__ = lazy_exports("autonomy.flight", _EXPORTS)
