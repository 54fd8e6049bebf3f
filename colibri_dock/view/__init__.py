"""The operator's live view (``colibri-dock run|sim --view [HOST:]PORT``) and its loop hook.

The control loops (:class:`~colibri_dock.runtime.RigRuntime`, the simulation's
:class:`~colibri_dock.sim.trial.TrialRunner`) take an optional ``observer`` and call it once per
cycle with keyword arguments (``t, now, q, estimate, step, robot_state, planner, safety, frame``
and, where known, ``enabled``, ``world``, ``trial``). :class:`ViewPublisher` is that observer:
it drops the newest state into a one-slot buffer that :class:`ViewServer` serves read-only
(docs/view.md).
"""

from __future__ import annotations

from colibri_dock.view.publisher import LatestSlot, Snapshot, ViewPublisher
from colibri_dock.view.server import ViewServer, parse_view_address

__all__ = ["LatestSlot", "LiveView", "Snapshot", "ViewPublisher", "ViewServer", "fan_out", "parse_view_address"]


class LiveView:
    """A publisher and its server for one ``--view`` address (see :func:`parse_view_address`)."""

    def __init__(self, address: str, pace: float = 0.0, scene=None, label: str = "", fps: float = 15.0) -> None:
        host, port = parse_view_address(address)
        self.publisher = ViewPublisher(pace=pace, scene=scene, label=label)
        self.server = ViewServer(self.publisher.slot, host, port, fps=fps)

    @property
    def url(self) -> str:
        return self.server.url

    def close(self) -> None:
        self.server.close()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def fan_out(*observers):
    """One observer calling each of ``observers`` (None entries left out; None if none is left)."""
    live = [o for o in observers if o is not None]
    if not live:
        return None
    if len(live) == 1:
        return live[0]

    def call(**kwargs) -> None:
        for o in live:
            o(**kwargs)

    return call
