"""The view's HTTP server (stdlib ``http.server`` in a daemon thread), read-only.

``GET /`` the page, ``GET /state.json`` the newest state (``?after=SEQ`` waits up to 1 s for a
newer one), ``GET /frame.jpg`` the newest annotated camera image (``?after=SEQ`` likewise);
``HEAD`` for each. Every other method is answered 405: no request can enable or move the robot
(the server holds nothing but the one-slot buffer). Each snapshot is projected, drawn and
encoded at most once, in a handler thread, at most ``fps`` times per second whatever the number
of viewers; a viewer that asks less often simply gets fewer (newer) frames.
"""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import parse_qs, urlsplit

import numpy as np

from colibri_dock.view.publisher import LatestSlot, Snapshot

STAGES = ("acquire", "align_axis", "align_xy", "approach", "insert", "done")
LOOPBACK = "127.0.0.1"


def parse_view_address(text: str) -> tuple[str, int]:
    """``PORT`` (bound to 127.0.0.1), ``HOST:PORT`` or ``[IPv6]:PORT`` -> ``(host, port)``;
    ``ValueError`` with one line otherwise."""
    s = str(text).strip()
    host, sep, port = s.rpartition(":")
    if not sep:
        host, port = LOOPBACK, s
    host = host.strip("[]") if host else LOOPBACK
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"--view {text!r}: expected PORT or HOST:PORT with a port 0..65535")
    return host, int(port)


def banner(state: dict) -> str:
    """FAULT (robot fault / e-stop / watchdog or a latched safety fault), ENABLED (operator
    enable and drives on) or DISABLED."""
    r, s = state.get("robot", {}), state.get("safety", {})
    if r.get("fault") or r.get("estop") or r.get("watchdog") or s.get("fault") or s.get("estop_latched"):
        return "FAULT"
    return "ENABLED" if state.get("enabled") and r.get("enabled") else "DISABLED"


def stage_progress(state: dict) -> tuple[float | None, str]:
    """Progress of the current stage in [0, 1] (None: no measure) and what it is measured by."""
    stage, tel, lim = state.get("stage"), state.get("plan", {}), state.get("limits", {})
    start = state.get("stage_start", {})

    def ratio(err, tol):
        return None if err is None else float(min(1.0, tol / max(err, 1e-9)))

    if stage == "align_axis" and "axis_err_rad" in tel:
        e, tol = tel["axis_err_rad"], lim["axis_tol_rad"]
        return ratio(e, tol), f"axis {np.degrees(e):.2f} deg (tol {np.degrees(tol):.2f})"
    if stage == "align_xy" and "lateral_mm" in tel:
        e = tel["lateral_mm"]
        return ratio(e, lim["xy_tol_mm"]), f"off the ray {e:.3f} mm (tol {lim['xy_tol_mm']:.3f})"
    for key, name in (("remaining_mm", "approach"), ("insert_remaining_mm", "insert")):
        if stage == name and key in tel:
            s0 = start.get(f"{stage}:{key}")
            p = None if not s0 or s0 <= 0 else float(np.clip(1.0 - tel[key] / s0, 0.0, 1.0))
            return p, f"{tel[key]:.2f} mm to go"
    if stage == "done":
        return 1.0, state.get("reason", "")
    if stage == "aborted":
        return None, state.get("reason", "")
    return None, "searching for the trocar" if stage == "acquire" else ""


def view_state(snap: Snapshot, seq: int) -> dict:
    """The JSON state of one snapshot: what was published (``wall``: its wall-clock time), plus
    the markers in pixels, the banner and the stage's progress."""
    from colibri_dock.perception.geometry import calibrated_tip_px
    from colibri_dock.view.publisher import derive
    from colibri_dock.view.scene import overlay_geometry

    st = dict(snap.state)
    a = snap.arrays
    d = derive(snap)
    est = a.get("estimate")
    st.update(tip_base=d["tip_base"], speed_mm_s=d["speed_mm_s"], distance_mm=d["distance_mm"],
              estimate=None if est is None else est.to_json())
    tip_pred = None if snap.camera is None else calibrated_tip_px(snap.camera, a["T_tool_cam"])
    st["geometry"] = (None if snap.camera is None else
                      overlay_geometry(snap.camera, d["T_base_cam"], st.get("estimate"), a.get("tep_base"),
                                       a.get("tep_cov"), a.get("axis_base"), tip_pred))
    st["tep_base"] = None if a.get("tep_base") is None else [float(x) for x in a["tep_base"]]
    cov = a.get("tep_cov")
    st["tep_std_mm"] = None if cov is None else float(np.sqrt(max(np.linalg.eigvalsh(cov)[-1], 0.0)))
    st["banner"] = banner(st)
    st["stage_index"] = STAGES.index(st["stage"]) if st.get("stage") in STAGES else -1
    st["stage_progress"], st["stage_metric"] = stage_progress(st)
    st["seq"] = seq
    return st


def frame_rgb(snap: Snapshot, geometry: dict | None, max_width: int = 960) -> np.ndarray:
    """The snapshot's camera image (or the drawn one of a simulated world, or a grey field), at
    most ``max_width`` wide, with the markers. Made small first: drawing and encoding then cost
    (and hold the interpreter) less."""
    import cv2

    from colibri_dock.view.publisher import derive
    from colibri_dock.view.scene import annotate, schematic_frame

    cam = snap.camera
    world = derive(snap)["world"] if snap.kinematics is not None else None
    w0, h0 = (cam.width, cam.height) if cam is not None else (640, 360)
    w = min(w0, int(max_width))
    h = max(1, int(round(h0 * w / w0)))
    if snap.image is not None:
        img = cv2.resize(snap.image, (w, h), interpolation=cv2.INTER_AREA)  # a new array: the loop's stays
    elif world is not None and cam is not None:
        tro = snap.trocar
        img = schematic_frame(cam.scaled(w, h), world[0], world[1], getattr(tro, "hub_diameter_mm", 2.0),
                              getattr(tro, "lumen_diameter_mm", 0.65))
    else:
        img = np.full((h, w, 3), 40, np.uint8)
    return annotate(img, geometry or {}, copy=False)


class ViewCache:
    """The newest state and JPEG, each made once per snapshot (at most ``fps`` JPEGs per second,
    at most ``max_width`` px wide); the state and the JPEG have their own locks, so a state
    request never waits for an encode."""

    def __init__(self, slot: LatestSlot, fps: float = 15.0, jpeg_quality: int = 80, max_width: int = 960) -> None:
        self.slot = slot
        self.interval_s = 1.0 / fps if fps > 0 else 0.0
        self.quality = int(jpeg_quality)
        self.max_width = int(max_width)
        self._state_lock = threading.Lock()
        self._jpeg_lock = threading.Lock()
        self._view: tuple[int, dict | None] = (-1, None)
        self._state: tuple[int, bytes] = (-1, b"")
        self._jpeg: tuple[int, bytes] = (-1, b"")
        self._last_encode = -np.inf
        self.encoded = 0

    def _view_state(self, seq: int, snap: Snapshot) -> dict:
        with self._state_lock:
            if self._view[0] != seq:
                self._view = (seq, view_state(snap, seq))
            return self._view[1]

    def state(self, seq: int, snap: Snapshot | None) -> bytes:
        body = {"seq": 0, "waiting": True} if snap is None else self._view_state(seq, snap)
        with self._state_lock:
            if self._state[0] != seq:
                self._state = (seq, json.dumps(_clean(body), allow_nan=False).encode())
            return self._state[1]

    def jpeg(self, after: int = -1) -> tuple[int, bytes]:
        """The newest JPEG for a viewer that has frame ``after``: the one made last when it is
        newer than that and younger than the frame interval (so viewers share each encode),
        else a new one once the interval has passed."""
        import cv2

        with self._jpeg_lock:
            wait = self._last_encode + self.interval_s - time.monotonic()
            if self._jpeg[0] > after and wait > 0:
                return self._jpeg
            if wait > 0:
                time.sleep(wait)  # this handler thread only: the loop never waits on a viewer
            seq, snap = self.slot.get()
            if self._jpeg[0] == seq:
                return self._jpeg
            if snap is None:
                img = np.full((360, 640, 3), 40, np.uint8)
            else:
                img = frame_rgb(snap, self._view_state(seq, snap)["geometry"], self.max_width)
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                                   [cv2.IMWRITE_JPEG_QUALITY, self.quality])
            self._last_encode = time.monotonic()
            self.encoded += 1
            self._jpeg = (seq, buf.tobytes())
            return self._jpeg


def _clean(x):
    """JSON-ready: numpy to Python, NaN / inf to None (a browser's JSON.parse rejects NaN)."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


class _Handler(BaseHTTPRequestHandler):
    server_version = "colibri-view"
    protocol_version = "HTTP/1.1"

    def log_message(self, format, *args) -> None:  # noqa: A002 - stdlib signature
        pass

    def _send(self, code: int, body: bytes, ctype: str, extra: dict | None = None, head: bool = False) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        for k, v in (extra or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if not head:
            self.wfile.write(body)

    def _get(self, head: bool) -> None:
        from colibri_dock.view.page import PAGE_HTML

        url = urlsplit(self.path)
        view: ViewServer = self.server.view  # type: ignore[attr-defined]
        if view.closed:  # keep-alive connections outlive shutdown(): end them, the page says so
            self.close_connection = True
            return
        after = parse_qs(url.query).get("after", [None])[0]
        if url.path in ("/state.json", "/frame.jpg") and after is not None and after.lstrip("-").isdigit():
            view.slot.wait_newer(int(after), 1.0)
        if url.path in ("/", "/index.html"):
            self._send(200, PAGE_HTML.encode(), "text/html; charset=utf-8", head=head)
        elif url.path == "/state.json":
            seq, snap = view.slot.get()
            self._send(200, view.cache.state(seq, snap), "application/json", head=head)
        elif url.path == "/frame.jpg":
            seq, body = view.cache.jpeg(int(after) if after is not None and after.lstrip("-").isdigit() else -1)
            self._send(200, body, "image/jpeg", {"X-Seq": str(seq)}, head=head)
        else:
            self._send(404, b"not found\n", "text/plain", head=head)

    def do_GET(self) -> None:  # noqa: N802 - stdlib name
        self._get(head=False)

    def do_HEAD(self) -> None:  # noqa: N802
        self._get(head=True)

    def _refuse(self) -> None:
        n = int(self.headers.get("Content-Length") or 0)
        if 0 < n <= 1 << 16:
            self.rfile.read(n)
        self._send(405, b"read-only view: only GET and HEAD\n", "text/plain", {"Allow": "GET, HEAD"})

    do_POST = do_PUT = do_DELETE = do_PATCH = do_OPTIONS = do_CONNECT = do_TRACE = _refuse  # noqa: N815


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True

    def handle_error(self, request, client_address) -> None:
        """A viewer that went away mid-answer is normal; anything else: one line on stderr."""
        import sys

        exc = sys.exc_info()[1]
        if not isinstance(exc, ConnectionError):
            print(f"view: {client_address[0]}: {type(exc).__name__}: {exc}", file=sys.stderr)


class ViewServer:
    """Serves a :class:`LatestSlot` at ``http://host:port/`` from a daemon thread (``port`` 0:
    any free port; see :attr:`url`). Use as a context manager or call :meth:`close`."""

    def __init__(self, slot: LatestSlot, host: str = LOOPBACK, port: int = 0, fps: float = 15.0) -> None:
        import socket

        self.slot = slot
        self.cache = ViewCache(slot, fps)
        self.closed = False
        _Server.address_family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.httpd = _Server((host, port), _Handler)
        self.httpd.view = self  # type: ignore[attr-defined]
        self.host, self.port = host, int(self.httpd.server_address[1])
        self._thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="colibri-view", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def close(self) -> None:
        self.closed = True
        self.httpd.shutdown()
        self.httpd.server_close()

    def __enter__(self) -> ViewServer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
