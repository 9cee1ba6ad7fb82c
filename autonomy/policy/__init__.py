"""autonomy.policy: the formation policy and the world it is trained in.
Observation, formation env (+ PettingZoo), route planner, map source, avoidance prior, MAPPO, the policy, its evaluation.

Names are loaded on first use (PEP 562), so ``import autonomy.policy`` does not pull in torch.
"""

from comms.lazy import lazy_exports

_EXPORTS = {
    "autonomy.policy.observation": ["ObservationConfig", "ObservationError", "build_observation"],
    "autonomy.policy.env_config": ["EnvConfig"],
    "autonomy.policy.formation_env": ["FormationEnv"],
    "autonomy.policy.formation_geometry": ["formation_error"],
    "autonomy.policy.model": ["FormationPolicy", "PolicyConfig"],
}
__all__, __getattr__, __dir__ = lazy_exports("autonomy.policy", _EXPORTS)
