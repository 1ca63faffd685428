"""Talking to SUMO: TraCI ids and modes, the command line, starting/reloading, and the libsumo slot.

libsumo and traci expose the same API (``sim.vehicle``, ``sim.simulation``...); the backend
holds either the ``libsumo`` module or a traci connection and uses them alike. Neither is
imported before a simulation is started.
"""

from __future__ import annotations

import contextlib
import weakref
from pathlib import Path
from typing import Any

from refpts_env.backends.base import BackendError
from refpts_env.backends.sumo.config import SumoConfig

# traci variable ids (identical in libsumo and traci.constants).
POS3D = 0x39
ANGLE = 0x43
SPEED = 0x40
LANE_ID = 0x51
LANE_INDEX = 0x52
LANEPOS = 0x56
LANEPOS_LAT = 0xB8
DISTANCE = 0x84
#: Subscribed for background and scripted vehicles / for connected agents.
BG_VARS = (POS3D, ANGLE, SPEED)
AGENT_VARS = (POS3D, ANGLE, SPEED, LANE_ID, LANE_INDEX, LANEPOS, LANEPOS_LAT, DISTANCE)

# Speed mode 32: no safe-speed, acceleration, deceleration or right-of-way checks, so a
# commanded speed is applied exactly (collisions are possible, as they must be).
SPEED_MODE_RAW = 32
# SUMO's default speed mode (all checks on), restored when a scripted vehicle is handed back.
SPEED_MODE_SUMO = 31
# Lane-change mode 0: no autonomous changes; TraCI requests are executed without regard
# for other drivers. Scripted vehicles use 256: TraCI requests avoid immediate collisions.
LC_MODE_AGENT = 0
LC_MODE_SCRIPTED = 256


def sumo_binary() -> str:
    """Path of the ``sumo`` executable shipped by the eclipse-sumo wheel."""
    import sumo  # (sets SUMO_HOME as a side effect)

    return str(Path(sumo.SUMO_HOME) / "bin" / "sumo")


def sumo_errors() -> tuple[type[BaseException], ...]:
    """The exception types a libsumo or traci call may raise."""
    import libsumo
    import traci

    return (libsumo.TraCIException, libsumo.FatalTraCIError, traci.TraCIException, traci.FatalTraCIError)


def sumo_args(cfg: SumoConfig, net_file: Path, route_files: str, seed: int, sim_dt: float) -> list[str]:
    """SUMO's command line (without the binary) for one episode."""
    args = [
        "--net-file", str(net_file),
        "--route-files", route_files,
        "--step-length", f"{sim_dt:.3f}",
        "--seed", str(seed),
        "--random", "false",
        "--begin", "0",
        "--no-step-log", "true",
        "--no-warnings", "true",
        "--duration-log.disable", "true",
        "--xml-validation", "never",
        "--collision.action", cfg.collision_action,
        "--collision.check-junctions", "true",
        "--collision.mingap-factor", f"{cfg.collision_mingap_factor:g}",
        "--time-to-teleport", "-1",
        "--eager-insert", "true",  # a blocked background backlog must not hold back the agents' insertion
        "--device.rerouting.probability", "0",
    ]  # fmt: skip
    if cfg.lanechange_duration_s > 0.0:
        args += ["--lanechange.duration", f"{cfg.lanechange_duration_s:g}"]
    return args + list(cfg.extra_args)


def open_simulation(connection: str, current: Any, args: list[str], label: str) -> Any:
    """Reload ``current`` with ``args``, or start a fresh simulation.

    Args:
        connection: ``"libsumo"`` or ``"traci"``.
        current: the simulation to reload; ``None`` starts a fresh one (a caller replacing a
            traci connection closes the old one first). A traci connection whose SUMO has died is
            closed and replaced by a fresh one.
        args: SUMO's command line without the binary.
        label: traci connection label (unused with libsumo).

    Returns:
        The ``libsumo`` module or the traci connection now running ``args``.
    """
    if connection == "libsumo":
        import libsumo

        if current is not None and libsumo.isLoaded():
            libsumo.load(args)
        else:
            if libsumo.isLoaded():
                libsumo.close()
            libsumo.start([sumo_binary(), *args])
        return libsumo
    import traci

    if current is not None:
        try:
            current.load(args)
            return current
        except (traci.FatalTraCIError, OSError):
            # SUMO died since the last episode (crash, killed, closed its socket): the connection is dead,
            # so this reset starts a fresh SUMO instead of failing once and leaving it to the next reset.
            close_simulation(current)
    traci.start([sumo_binary(), *args], label=label)
    return traci.getConnection(label)


def close_simulation(sim: Any) -> None:
    """Close a simulation (``None``: nothing to do); closing a dead connection does not raise."""
    if sim is None:
        return
    with contextlib.suppress(Exception):
        sim.close()


class _LibsumoSlot:
    """Who owns the process' single libsumo simulation.

    libsumo keeps one simulation per process (a second start silently replaces the
    first), so this one piece of state is necessarily process-level. Only a weak
    reference is kept: an owner that is garbage collected frees the slot.
    """

    __slots__ = ("_ref",)

    def __init__(self) -> None:
        self._ref: weakref.ref[Any] | None = None

    def owner(self) -> Any:
        return None if self._ref is None else self._ref()

    def claim(self, backend: Any) -> None:
        cur = self.owner()
        if cur is not None and cur is not backend:
            raise BackendError(
                "another SumoBackend already holds this process' libsumo simulation (libsumo runs one "
                'simulation per process); close the other env first, or use connection="traci" to run '
                "several in one process"
            )
        self._ref = weakref.ref(backend)

    def release(self, backend: Any) -> None:
        if self.owner() is backend:
            self._ref = None


LIBSUMO_SLOT = _LibsumoSlot()
