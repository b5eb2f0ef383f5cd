"""``EnvOptions``: everything ``gymnasium.make(task_id, ...)`` accepts besides the task (pure, no simulator).

It is the one form in which env options are passed and stored: ``options.make(task_id)`` builds the env, and
demo files, run configs and saved policies hold ``options.to_dict()``. ``EnvOptions.from_dict`` is strict
(unknown keys are errors); keys missing from a stored dict take their defaults, so files written before a field
existed still read as the options they were made with.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

from sugar_envs.observation import ObservationConfig, is_int, is_number

ROBOT_MESHES = ("lowpoly", "full")
"""Panda visual meshes: ``lowpoly`` (decimated, fast to render on a CPU) or ``full`` (ManiSkill's own)."""


@dataclass(frozen=True)
class EnvOptions:
    """Options of a Sugar keystep env (``gymnasium.make(task_id, options=EnvOptions(...))``)."""

    variation: int | None = 0
    """Variation used when ``reset`` gets none in ``options``; None draws one per episode."""
    observation: ObservationConfig = field(default_factory=ObservationConfig)
    """How the three cameras are rendered and fused into the point cloud."""
    robot_mesh: str = "lowpoly"
    """Panda visual mesh: ``lowpoly`` (decimated, fast on a CPU) or ``full`` (ManiSkill's original)."""
    max_retries: int = 10
    """Planning and execution attempts per keystep until the tool is within ``retry_tolerance``."""
    retry_tolerance: float = 0.05
    """Tool position error (m) that counts as reached."""
    sim_backend: str = "cpu"
    """ManiSkill physics backend."""
    render_backend: str | None = None
    """ManiSkill render backend; None = GPU where an NVIDIA device exists, else CPU."""

    def __post_init__(self) -> None:
        if self.variation is not None and not (is_int(self.variation) and self.variation >= 0):
            raise ValueError(f"variation must be None or an int >= 0, got {self.variation!r}")
        if not isinstance(self.observation, ObservationConfig):
            raise ValueError(f"observation must be an ObservationConfig, got {type(self.observation).__name__}")
        if self.robot_mesh not in ROBOT_MESHES:
            raise ValueError(f"robot_mesh must be one of {list(ROBOT_MESHES)}, got {self.robot_mesh!r}")
        if not (is_int(self.max_retries) and self.max_retries >= 1):
            raise ValueError(f"max_retries must be an int >= 1, got {self.max_retries!r}")
        if not (is_number(self.retry_tolerance) and self.retry_tolerance > 0):
            raise ValueError(f"retry_tolerance must be > 0, got {self.retry_tolerance!r}")
        if not (isinstance(self.sim_backend, str) and self.sim_backend):
            raise ValueError(f"sim_backend must be a non-empty string, got {self.sim_backend!r}")
        if self.render_backend is not None and not (isinstance(self.render_backend, str) and self.render_backend):
            raise ValueError(f"render_backend must be None or a non-empty string, got {self.render_backend!r}")

    def to_dict(self) -> dict:
        """Plain JSON types (lists for tuples), the form stored in files."""
        values = asdict(self)
        values["observation"] = self.observation.to_dict()
        return values

    @classmethod
    def from_dict(cls, values: dict) -> EnvOptions:
        """Strict: unknown keys (here or in ``observation``) are errors; missing keys take their defaults."""
        if isinstance(values, EnvOptions):
            return values
        if not isinstance(values, dict):
            raise ValueError(f"env options must be an EnvOptions or a dict of its fields, got {values!r}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown env option(s) {unknown}; known: {sorted(known)}")
        values = dict(values)
        if isinstance(values.get("observation"), dict):
            values["observation"] = ObservationConfig.from_dict(values["observation"])
        return cls(**values)

    def replace(self, **changes) -> EnvOptions:
        """A copy with some fields changed (``observation`` may be a dict of its fields to change)."""
        values = self.to_dict()
        if isinstance(changes.get("observation"), dict):
            changes["observation"] = {**values["observation"], **changes["observation"]}
        return EnvOptions.from_dict({**values, **changes})

    def make(self, task_id: str, render_mode: str | None = None, **gymnasium_kwargs):
        """``gymnasium.make(task_id, options=self, render_mode=...)``; extra keywords go to ``gymnasium.make``
        (for example ``max_episode_steps``)."""
        import gymnasium

        import sugar_envs  # noqa: F401  (registers the tasks)

        return gymnasium.make(task_id, options=self, render_mode=render_mode, **gymnasium_kwargs)
