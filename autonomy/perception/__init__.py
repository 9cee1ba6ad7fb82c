"""autonomy.perception: what a UAV makes of the leader's (decoded) camera image.
The obstacle detector and its training, localisation to the ground, the EKF obstacle map (and its compiled batch over many worlds for
the training env), their evaluation
and the one matcher of predictions to the truth.

Names are loaded on first use (PEP 562), so ``import autonomy.perception`` does not pull in torch.
"""

from comms.lazy import lazy_exports

_EXPORTS = {
    "autonomy.perception.detector": ["Detector", "DetectorConfig", "load_detector"],
    "autonomy.perception.localise": ["localise", "measurement_cov", "points_in_footprint"],
    "autonomy.perception.matching": ["match_to_truth"],
    "autonomy.perception.obstacle_map": ["ObstacleMap", "ObstacleMapConfig", "Track"],
    "autonomy.perception.obstacle_map_batched": ["BatchedObstacleMaps"],
}
__all__, __getattr__, __dir__ = lazy_exports("autonomy.perception", _EXPORTS)
