"""How a command that enabled the drives ends: stop, wait for rest, disable, say so.

:func:`drives_off` is the one exit path of ``colibri-dock run`` and of the bench commands that
enable (``robot home``, ``robot move``): a controlled ``STOP``, a short wait until the robot is
at rest, then ``ENA 0``, and one line saying whether the drives are confirmed off. With the
drives disabled the device watchdog is disarmed, so the next command starts without a
``robot clear``. :func:`sigterm_as_interrupt` turns SIGTERM into :class:`Terminated` (a
``KeyboardInterrupt``), so a terminated command takes the same path as Ctrl-C.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from dataclasses import dataclass


class Terminated(KeyboardInterrupt):
    """SIGTERM arrived (handled like Ctrl-C: commanded stop, drives off, exit 130)."""


@dataclass
class DrivesOff:
    """The outcome of :func:`drives_off`: ``confirmed`` when the robot reported disabled."""

    confirmed: bool
    message: str

    def __str__(self) -> str:
        return self.message


def drives_off(robot, rest_timeout_s: float = 0.5, watchdog_s: float | None = None) -> DrivesOff:
    """``STOP``, wait (at most ``rest_timeout_s``) until at rest, ``ENA 0``, read back the state.
    After a lost link it re-arms the link once and tries ``ENA 0`` again (a glitch, not a cut
    cable). Never raises: a failure gives ``confirmed=False`` and a message naming the device
    watchdog (``watchdog_s``) as what stops the drives then."""
    errors: list[str] = []
    _try(robot.stop, errors)
    _try(lambda: _wait_rest(robot, rest_timeout_s), errors)
    _try(lambda: robot.enable(False), errors)
    confirmed, reason = _confirmed_off(robot, errors)
    client = getattr(robot, "client", None)
    if not confirmed and client is not None and getattr(client, "link_lost", False):
        client.reset_link()
        _try(lambda: robot.enable(False), errors)
        confirmed, reason = _confirmed_off(robot, errors)
    if confirmed:
        tail = f" (robot fault latched: {reason})" if reason else ""
        return DrivesOff(True, f"drives: stopped and disabled{tail}")
    why = errors[-1] if errors else reason or "the robot did not confirm"
    wdg = f"{watchdog_s * 1000:.0f} ms " if watchdog_s else ""
    return DrivesOff(False, f"drives: NOT confirmed off ({why}); the device watchdog {wdg}stops them "
                            f"when this host goes quiet")


def _try(step, errors: list[str]) -> None:
    try:
        step()
    except Exception as exc:  # noqa: BLE001 - every step is tried; the final state decides
        errors.append(f"{type(exc).__name__}: {exc}")


def _confirmed_off(robot, errors: list[str]) -> tuple[bool, str]:
    try:
        st = robot.state()
    except Exception as exc:  # noqa: BLE001
        errors.append(f"{type(exc).__name__}: {exc}")
        return False, ""
    return (not st.enabled and not st.moving and not st.extra.get("link_lost", False)), st.fault_reason


def _wait_rest(robot, timeout_s: float) -> None:
    clock = robot.clock
    t_end = clock.now() + timeout_s
    while clock.now() < t_end:
        st = robot.state()
        if not st.moving or st.fault:
            return
        clock.sleep(0.01)


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block SIGTERM raises :class:`Terminated` in the main thread (elsewhere: no-op)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def _raise(signum, frame):
        raise Terminated("SIGTERM")

    old = signal.signal(signal.SIGTERM, _raise)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)
