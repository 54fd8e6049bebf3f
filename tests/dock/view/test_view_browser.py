"""The live view in a real headless Chromium (Debian's package; missing chromium fails, it does
not skip): the page loads, the image updates, the overlay and the panels follow the state."""

import numpy as np

from colibri_core.transforms import invert_T, make_T
from colibri_dock.view import LatestSlot, Snapshot, ViewServer
from colibri_dock.view.browser import HeadlessChromium, find_chromium
from tests.train_fixtures import nominal_camera

CAMERA = nominal_camera(640, 360)
T_TOOL_CAM = invert_T(make_T(t=np.array([0.0, 3.0, 25.0])))  # the tip 25 mm in front of the camera


class _Trocar:
    hub_diameter_mm = 2.0
    lumen_diameter_mm = 0.65


class _Kinematics:
    """The tool where the camera sits at the base origin (T_base_cam = identity)."""

    def forward(self, q):
        return invert_T(T_TOOL_CAM)


def snapshot(stage: str, tep_base, fault: str | None = None, refusal: dict | None = None) -> Snapshot:
    """A published cycle with the camera at the base origin looking down +Z, a grey image."""
    state = {"t": 1.0, "label": "browser test", "trial": None, "stage": stage, "paused": False, "reason": "",
             "enabled": True, "robot": {"enabled": True, "homed": True, "moving": True, "fault": False,
                                        "estop": False, "watchdog": False, "fault_reason": ""},
             "safety": {"fault": fault, "estop_latched": False, "last_refusal": refusal, "events": 0},
             "plan": {"axis_err_rad": 0.02}, "q": [0.0] * 5, "estimate": None,
             "perception": {"rate_hz": 30.0, "latency_ms": 20.0, "since_good_s": 0.03, "stale_after_s": 0.2},
             "stage_start": {}, "limits": {"axis_tol_rad": 0.01, "xy_tol_mm": 0.05, "approach_tol_mm": 0.05,
                                           "insertion_depth_mm": 2.0, "acquire_frames": 5}, "wall": 0.0}
    arrays = {"q": np.zeros(5), "prev": None, "T_tool_cam": T_TOOL_CAM, "tep_base": np.asarray(tep_base, float),
              "tep_cov": np.eye(3) * 0.01, "axis_base": np.array([0.0, 0.0, -1.0])}
    return Snapshot(state, arrays, np.full((CAMERA.height, CAMERA.width, 3), 90, np.uint8), None,
                    camera=CAMERA, trocar=_Trocar(), kinematics=_Kinematics())


def _marker_in_page(browser, png: bytes) -> np.ndarray:
    """The centroid of the TEP-estimate colour inside the page's camera image, in camera pixels."""
    import cv2

    shot = cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    x, y, w, h = browser.evaluate("(() => { const r = document.getElementById('cam').getBoundingClientRect();"
                                  " return [r.x, r.y, r.width, r.height]; })()")
    crop = shot[int(round(y)):int(round(y + h)), int(round(x)):int(round(x + w))].astype(int)
    cyan = (crop[..., 2] > 180) & (crop[..., 1] > 140) & (crop[..., 0] < 90)
    ys, xs = np.nonzero(cyan)
    assert len(xs) > 10, "no TEP marker in the page's image"
    s = CAMERA.width / w
    return np.array([(np.median(xs) + 0.5) * s - 0.5, (np.median(ys) + 0.5) * s - 0.5])


def test_chromium_is_installed():
    assert find_chromium()  # FileNotFoundError (a failure) when the set-up did not install it


def test_page_loads_updates_and_follows_the_state():
    slot = LatestSlot()
    a_px = CAMERA.project(np.array([[-4.0, -2.0, 40.0]]))[0]
    b_px = CAMERA.project(np.array([[5.0, 2.5, 40.0]]))[0]
    slot.put(snapshot("align_axis", [-4.0, -2.0, 40.0]))
    with ViewServer(slot, "127.0.0.1", 0) as server, HeadlessChromium(1200, 700) as browser:
        browser.goto(server.url)
        browser.wait_for("document.body.dataset.stage === 'align_axis' && document.body.dataset.frames >= 1")
        zoom_a = browser.wait_for("document.getElementById('zoom').style.backgroundPosition")
        browser.evaluate("document.head.insertAdjacentHTML('beforeend', "
                         "'<style>#zoom, #zoomlabel { visibility: hidden; }</style>')")  # the x4 inset is cyan-framed
        assert browser.evaluate("document.getElementById('banner').textContent") == "ENABLED"
        assert browser.evaluate("document.getElementById('stage').textContent") == "ALIGN AXIS"
        dist = np.linalg.norm(np.array([-4.0, -2.0, 40.0]) - [0.0, 3.0, 25.0])  # tip to TEP
        assert browser.evaluate("document.getElementById('dist').textContent") == f"{dist:.2f} mm"
        assert browser.evaluate("document.getElementById('cam').naturalWidth") == CAMERA.width
        np.testing.assert_allclose(_marker_in_page(browser, browser.screenshot()), a_px, atol=2.5)
        frames = int(browser.evaluate("document.body.dataset.frames"))
        slot.put(snapshot("approach", [5.0, 2.5, 40.0], fault="velocity: too fast",
                          refusal={"t": 0.9, "check": "velocity", "message": "joint 0 too fast"}))
        browser.wait_for("document.body.dataset.stage === 'approach' && document.body.dataset.frameSeq === '2'")
        assert int(browser.evaluate("document.body.dataset.frames")) > frames  # the image was replaced
        assert browser.evaluate("document.getElementById('banner').textContent") == "FAULT"
        assert "velocity" in browser.evaluate("document.getElementById('refusal').textContent")
        assert browser.evaluate("document.getElementById('st_approach').className") == "now"
        assert browser.evaluate("document.getElementById('zoom').style.backgroundPosition") != zoom_a
        marker = _marker_in_page(browser, browser.screenshot())
        np.testing.assert_allclose(marker, b_px, atol=2.5)
        assert np.hypot(*(marker - a_px)) > 100


def test_the_zoom_inset_comes_when_the_state_arrives_after_its_frame():
    """The page polls frames and states apart: a first frame loaded before the first state has no
    TEP to zoom to; the state's arrival must then show the inset (it waited for the next frame, which
    a paused run never sends: the flake of this file's first test under load)."""
    slot = LatestSlot()
    slot.put(snapshot("align_axis", [-4.0, -2.0, 40.0]))
    with ViewServer(slot, "127.0.0.1", 0) as server, HeadlessChromium(1200, 700) as browser:
        browser.goto(server.url)
        browser.wait_for("document.body.dataset.frames >= 1 && document.getElementById('zoom').style.display")
        shown = browser.evaluate("(() => { const s = lastState; lastState = null;"
                                 " zoomTo(document.getElementById('cam').src);"   # the frame first: hidden
                                 " const before = document.getElementById('zoom').style.display;"
                                 " render(s); return [before, document.getElementById('zoom').style.display]; })()")
        assert shown == ["none", "block"]


def test_page_says_stale_then_connection_lost():
    slot = LatestSlot()
    slot.put(snapshot("approach", [0.0, 0.0, 40.0]))
    server = ViewServer(slot, "127.0.0.1", 0)
    with HeadlessChromium(1000, 600) as browser:
        try:
            browser.goto(server.url)
            browser.wait_for("document.body.dataset.stage === 'approach'")
            text = browser.wait_for("document.getElementById('conn').textContent.startsWith('STALE') && "
                                    "document.getElementById('conn').textContent", timeout_s=10)
            assert "no new cycle" in text  # the runtime publishes nothing new: not shown as live
        finally:
            server.close()
        browser.wait_for("document.getElementById('conn').textContent === 'CONNECTION LOST'", timeout_s=10)
        assert browser.evaluate("document.getElementById('banner').textContent") == "NO DATA"
