"""The recorder interface and the plumbing every built-in recorder shares."""

from __future__ import annotations

from typing import Any, Protocol

from refpts_env.frame import FrameRecord


class EpisodeSpec(Protocol):
    """What recorders read of the scenario (``refpts_env.scenario.ScenarioConfig`` has all of it).

    Recorders take this instead of importing the scenario module, which itself lists the
    recorders' names to validate ``metrics.recorders``.
    """

    @property
    def agents(self) -> tuple[Any, ...]:
        """The connected agents (each with a ``name``)."""
        ...

    @property
    def ego_indices(self) -> tuple[int, ...]:
        """Indices of the evaluated egos."""
        ...

    @property
    def frame_dt(self) -> float:
        """Seconds per frame."""
        ...

    @property
    def metrics(self) -> Any:
        """The ``[metrics]`` settings (``MetricsConfig``)."""
        ...

    @property
    def observation(self) -> Any:
        """The ``[observation]`` settings (its ``range_m`` is the perfect-perception range)."""
        ...


Summary = dict[str, dict[str, float]]


def row_metrics(
    prefix: str, values: dict[str, float], units: dict[str, str], counts: frozenset[str] | tuple[str, ...] = ()
) -> dict[str, float | int]:
    """A metric dict as row columns: ``prefix + name`` with the unit appended (``_m``, ``_s``), counts as ints.

    Row columns carry their units (``track_amotp_m``, ``min_ttc_s``); counts are integers; a
    missing value is NaN (see ``docs/columns.md``).
    """
    out: dict[str, float | int] = {}
    for k, v in values.items():
        name = prefix + k + (f"_{units[k]}" if k in units else "")
        out[name] = int(v) if k in counts and v == v else v
    return out


class Recorder(Protocol):
    """Observes frame records; summarizes the episode per evaluated ego."""

    def reset(self, seed: int) -> None:
        """Forget the last episode (``seed`` names the new one)."""
        ...

    def observe(self, record: FrameRecord) -> None:
        """Take one frame (called for the reset frame and after every step, in order)."""
        ...

    def summary(self) -> Summary:
        """``{ego name: {metric: value}}`` over the frames observed since :meth:`reset`."""
        ...


class EgoRecorder:
    """Shared plumbing: the scenario, its evaluated egos and their names."""

    def __init__(self, cfg: EpisodeSpec) -> None:
        self.cfg = cfg
        self.egos = cfg.ego_indices
        self.names = tuple(a.name for a in cfg.agents)
        self.seed = 0

    def reset(self, seed: int) -> None:
        self.seed = seed


__all__ = ["EgoRecorder", "EpisodeSpec", "Recorder", "Summary", "row_metrics"]
