"""autonomy: what flies on each UAV, and the training of its detector and policy.

Three sub-packages: ``autonomy.perception`` (detector and its training, localisation, the EKF
obstacle map, perception evaluation), ``autonomy.policy`` (the observation function shared by
training and flight, the formation environment, route planner and map source, MAPPO, the
policy and its evaluation) and ``autonomy.flight`` (the agent process, the collision shield,
local sensing, the swarm launcher). Imports ``comms`` and the pure parts of ``sitl``.

Names are loaded on first use (PEP 562), so ``import autonomy`` does not pull in torch.
"""

from comms.lazy import lazy_exports

from .flight import _EXPORTS as _FLIGHT_EXPORTS
from .perception import _EXPORTS as _PERCEPTION_EXPORTS
from .policy import _EXPORTS as _POLICY_EXPORTS

_EXPORTS = {**_PERCEPTION_EXPORTS, **_POLICY_EXPORTS, **_FLIGHT_EXPORTS}
__all__, __getattr__, __dir__ = lazy_exports("autonomy", _EXPORTS)
