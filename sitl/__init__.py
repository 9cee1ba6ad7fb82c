"""sitl: the simulator. World and scenarios, batched multirotor dynamics, the leader's camera,
and (in ``sitl.vehicle`` / ``sitl.server`` and the modules beside them) MAVLink vehicles that behave like ArduPilot or PX4.

The pure parts (world, dynamics, camera) import nothing but numpy/cv2 and are shared with
the training environment and the perception code.
"""

from .camera import (CameraModel, CameraPose, footprint_corners_ne, pixel_to_world, project_obstacles,
                     render_camera, sample_training_views, world_to_pixel)
from .dynamics import (AIRFRAMES, MODE_ACCEL, MODE_IDLE, MODE_POSITION, MODE_VELOCITY, Airframe, Collisions,
                       Command, VehicleState, WindConfig, detect_collisions, hold_command, initial_state, step)
from .world import (SCENARIOS, ScenarioConfig, ScenarioError, World, generate_worlds, load_scenario,
                    scenario_by_name, start_positions)

__all__ = [
    "CameraModel", "CameraPose", "footprint_corners_ne", "pixel_to_world", "project_obstacles", "render_camera",
    "sample_training_views", "world_to_pixel",
    "AIRFRAMES", "MODE_ACCEL", "MODE_IDLE", "MODE_POSITION", "MODE_VELOCITY", "Airframe", "Collisions", "Command",
    "VehicleState", "WindConfig", "detect_collisions", "hold_command", "initial_state", "step",
    "SCENARIOS", "ScenarioConfig", "ScenarioError", "World", "generate_worlds", "load_scenario", "scenario_by_name",
    "start_positions",
]
