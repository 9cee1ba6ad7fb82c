"""autonomy: what flies on each UAV, and the training of its detector and policy.

Perception (detector, localisation, EKF obstacle map), local sensing, the observation
function shared by training and flight, the formation environment, MAPPO and the policy,
the collision shield, the agent process and the swarm launcher. Imports ``comms`` and the
pure parts of ``sitl``.

Names are loaded on first use (PEP 562), so ``import autonomy`` does not pull in torch.
"""

from comms.lazy import lazy_exports

_EXPORTS = {
    "autonomy.detector": ["Detector", "DetectorConfig", "load_detector"],
    "autonomy.localise": ["localise", "measurement_cov", "points_in_footprint"],
    "autonomy.obstacle_map": ["ObstacleMap", "ObstacleMapConfig", "Track"],
    "autonomy.sensing": ["discs_from_ranges", "ranges_from_obstacle_distance"],
    "autonomy.observation": ["ObservationConfig", "ObservationError", "build_observation"],
    "autonomy.formation_env": ["EnvConfig", "FormationEnv", "formation_error"],
    "autonomy.policy": ["FormationPolicy", "PolicyConfig"],
    "autonomy.safety": ["ShieldConfig", "shield_acceleration"],
    "autonomy.agent": ["Agent", "AgentConfig", "AgentError", "AutopilotLink"],
    "autonomy.launcher": ["LaunchConfig", "Mission", "launch"],
}
__all__, __getattr__, __dir__ = lazy_exports("autonomy", _EXPORTS)
