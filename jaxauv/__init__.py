"""jaxauv: a differentiable JAX simulator of an in-pipe inspection AUV and its switching PID."""

from .controller import Controller, ControllerState, controller_init, controller_step, make_controller
from .dynamics import PlantInput, PlantState
from .jets import AXES, ROWS, Jets, allocation_matrix, derive_switching_table
from .pid import Gains
from .simulate import Scenario, Trajectory, make_scenario, rollout, simulate, simulate_batch
from .vehicle import COEFFICIENT_SETS, Hydro, Pumps, Vehicle, coefficients, make_vehicle, paper_vehicle
from .metrics import StepInfo, step_info
from .sensors import Sensors, make_sensors
from .sonar import Pipe, SonarArray, make_pipe, paper_sonars, triangulate, wall_distances
from .io import ConfigError, load_gains, load_scenario, paper_gains, recommended_gains, save_gains
from .wall import Wall, make_wall

__all__ = [
    "AXES", "COEFFICIENT_SETS", "Controller", "ControllerState", "Gains", "Hydro", "Jets", "PlantInput",
    "PlantState", "Pumps", "ROWS", "Scenario", "Trajectory", "Vehicle", "allocation_matrix",
    "coefficients", "controller_init", "controller_step", "derive_switching_table", "make_controller",
    "make_scenario", "make_vehicle", "paper_vehicle", "rollout", "simulate", "simulate_batch", "StepInfo", "step_info",
    "Pipe", "Sensors", "SonarArray", "make_pipe", "make_sensors", "paper_sonars", "triangulate", "wall_distances",
    "ConfigError", "load_gains", "load_scenario", "paper_gains", "recommended_gains", "save_gains",
    "Wall", "make_wall",
]
__version__ = "0.1.0"
