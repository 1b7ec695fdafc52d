"""The harness's exceptions. The CLI maps them to exit codes: bad input (ScenarioError) -> 2,
a failed episode (EpisodeError and its subclass PlantError) -> 1."""


class NscbfError(Exception):
    """Base of every error the harness raises on purpose."""


class ScenarioError(NscbfError, ValueError):
    """A scenario file that cannot be used: the message names the file and the dotted key,
    e.g. ``scenarios/x.toml: task.waypoints[2].t: must be greater than the previous waypoint's 1.5``."""


class EpisodeError(NscbfError, RuntimeError):
    """An episode that started and then failed (controller error, non-finite state, ...)."""


class PlantError(EpisodeError):
    """The MuJoCo plant refused a command or raised a warning (instability, bad control); the message
    names the warning and the simulation time."""
