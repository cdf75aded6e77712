"""The `nfwm serve` page in a real headless browser: Debian's chromium driven by selenium.

Needs /usr/bin/chromium and /usr/bin/chromedriver (`apt-get install -y chromium chromium-driver`;
.ci/run installs them); selenium is given the driver's path, so it downloads nothing. With
NFWM_SCREENSHOTS=DIR set, the tests also write DIR/viewer_ballistic.png and DIR/viewer_arm.png
(docs/figures holds the ones docs/viewer.md shows).
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

import pytest

CHROMIUM, DRIVER = Path("/usr/bin/chromium"), Path("/usr/bin/chromedriver")
pytestmark = pytest.mark.skipif(
    not (CHROMIUM.exists() and DRIVER.exists()),
    reason="needs Debian's chromium and chromedriver: apt-get install -y chromium chromium-driver",
)
webdriver = pytest.importorskip("selenium.webdriver", reason="needs selenium: pip install -e '.[test]'")

from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.action_chains import ActionChains
from selenium.webdriver.common.by import By
from selenium.webdriver.support.ui import Select, WebDriverWait

from test_serve import ARC, serve_process, stop

FLAGS = (
    "--headless --no-sandbox --disable-gpu --disable-dev-shm-usage --disable-background-networking "
    "--disable-component-update --disable-sync --no-first-run"
).split()
SHOTS = os.environ.get("NFWM_SCREENSHOTS")

# The intensity-weighted centre (x, y) of a canvas's red channel, and its total, in canvas pixels.
CANVAS_CENTRE = """
const c = document.getElementById(arguments[0]);
const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
let m = 0, x = 0, y = 0;
for (let i = 0; i < d.length; i += 4) {
  const v = d[i], p = i / 4;
  m += v; x += v * (p % c.width); y += v * Math.floor(p / c.width);
}
return m > 0 ? [x / m, y / m, m] : [null, null, 0];
"""


@pytest.fixture(scope="module")
def url():
    proc, url = serve_process()
    yield url
    stop(proc)


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for flag in FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={tempfile.mkdtemp(dir=tmp_path_factory.mktemp('chromium'))}")
    options.add_argument("--window-size=1400,1000")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(str(DRIVER)), options=options)
    yield driver
    driver.quit()


def wait(browser, condition, timeout: float = 30.0, what: str = ""):
    return WebDriverWait(browser, timeout, poll_frequency=0.05).until(lambda b: condition(b), what)


def step(browser) -> int:
    return int(browser.execute_script("return document.body.dataset.t || -1"))


def open_page(browser, url) -> None:
    browser.get(url)
    wait(browser, lambda b: b.find_element(By.ID, "connection").text == "connected", what="the socket opens")
    wait(browser, lambda b: step(b) >= 0, what="the first frame")


def errors(browser) -> list[dict]:
    return [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]


def screenshot(browser, name: str) -> None:
    if SHOTS:
        Path(SHOTS).mkdir(parents=True, exist_ok=True)
        browser.save_screenshot(str(Path(SHOTS) / f"viewer_{name}.png"))


def launch(browser, x: float, y: float, vx: float, vy: float) -> None:
    """Drag on the true world from field fraction (x, y) for a launch of (vx, vy) px/step."""
    canvas = browser.find_element(By.ID, "truth-overlay")
    w, h = canvas.size["width"], canvas.size["height"]
    per_px = w / 32  # canvas pixels per field pixel (the ballistic field is 32 x 32)
    start = (x * 31 + 0.5) * per_px - w / 2, (y * 31 + 0.5) * per_px - h / 2  # offsets from the centre
    drag = vx * 8 * per_px, vy * 8 * per_px  # the page launches at the drag / 8 field px per step
    chain = ActionChains(browser).move_to_element_with_offset(canvas, round(start[0]), round(start[1]))
    chain.click_and_hold().move_by_offset(round(drag[0]), round(drag[1])).release().perform()


def test_the_page_loads_with_no_console_error(browser, url):
    open_page(browser, url)
    assert errors(browser) == []
    assert browser.find_element(By.ID, "world").get_attribute("disabled") is None  # two worlds to choose
    assert browser.title.startswith("nfwm")


def test_a_launch_makes_the_prediction_fall_blind(browser, url):
    open_page(browser, url)
    empty = browser.execute_script(CANVAS_CENTRE, "pred")
    launch(browser, ARC["x"], ARC["y"], ARC["vx"], ARC["vy"])
    samples = {}
    for t in (20, 30, 44):  # the thrown ball's top is at t = 20 (at 1 px/step up, 0.05 px/step^2 down)
        wait(browser, lambda b: step(b) >= t, what=f"step {t}")
        samples[t] = browser.execute_script(CANVAS_CENTRE, "pred")
        if t == 30:
            screenshot(browser, "ballistic")
    assert empty[2] == 0 and all(s[2] > 0 for s in samples.values())  # the prediction canvas changed
    scale = browser.find_element(By.ID, "pred").size["width"] / 32
    ys = [samples[t][1] / scale for t in (20, 30, 44)]  # field pixels, y down
    assert ys[0] < ys[1] < ys[2] and ys[2] - ys[0] > 5, ys  # the bright blob moves downwards
    phase = browser.find_element(By.ID, "phase").text
    assert phase == "blind" and browser.find_element(By.ID, "p-error").text != "-"
    assert errors(browser) == []


def test_the_arm_sliders_move_the_real_arm(browser, url):
    open_page(browser, url)
    Select(browser.find_element(By.ID, "world")).select_by_value("arm")
    wait(browser, lambda b: b.find_element(By.ID, "arm-panel").is_displayed(), what="the arm panel")
    start = step(browser)
    wait(browser, lambda b: step(b) > start + 10, what="the arm runs")
    before = browser.execute_script(CANVAS_CENTRE, "truth")
    slider = browser.find_element(By.ID, "m1")  # shoulder R: the arm leans right at R = 1
    browser.execute_script("arguments[0].value = 1; arguments[0].dispatchEvent(new Event('input'))", slider)
    browser.execute_script("document.activeElement.blur()")  # keys go to the page, not the world selector
    ActionChains(browser).send_keys("r" * 10).perform()  # R raises elbow R, 0.1 a press
    now = step(browser)
    wait(browser, lambda b: step(b) > now + 15, what="the arm moves")
    after = browser.execute_script(CANVAS_CENTRE, "truth")
    assert after[0] - before[0] > 20, (before, after)  # canvas pixels: the arm's mass moved right
    assert float(browser.find_element(By.ID, "m3").get_attribute("value")) > 0.5
    assert browser.find_element(By.ID, "driver-policy").get_attribute("disabled") is not None  # no policy shipped
    assert "catching run directory" in browser.find_element(By.ID, "policy-note").text
    now = step(browser)
    browser.find_element(By.ID, "drop").click()
    wait(browser, lambda b: step(b) < now, what="a new episode")
    wait(browser, lambda b: b.find_element(By.ID, "phase").text == "blind" and step(b) >= 8, what="a blind episode")
    screenshot(browser, "arm")
    assert errors(browser) == []


def test_a_malformed_message_gets_an_error_and_the_page_keeps_working(browser, url):
    open_page(browser, url)
    browser.execute_script('window.nfwmViewer.socket.send(\'{"type": "launch", "x": 7}\')')
    message = browser.find_element(By.ID, "message")
    wait(browser, lambda b: "lacks field" in message.text, what="the error")
    assert "error" in message.get_attribute("class")
    browser.execute_script("window.nfwmViewer.socket.send(arguments[0])", "x" * 10_000)
    wait(browser, lambda b: "too large" in message.text, what="the size error")
    browser.execute_script("window.nfwmViewer.socket.send(arguments[0])", json.dumps({"type": "play", "extra": 1}))
    wait(browser, lambda b: "unexpected field" in message.text, what="the field error")
    launch(browser, ARC["x"], ARC["y"], ARC["vx"], ARC["vy"])
    wait(browser, lambda b: step(b) >= 10, what="the launch still runs")
    browser.find_element(By.ID, "play").click()  # pause
    wait(browser, lambda b: b.find_element(By.ID, "play").text == "play", what="paused")
    paused = step(browser)
    browser.find_element(By.ID, "step").click()
    wait(browser, lambda b: step(b) == paused + 1, what="one step")
    assert browser.execute_script("return window.nfwmViewer.socket.readyState") == 1  # still open
    time.sleep(0.3)
    assert step(browser) == paused + 1 and errors(browser) == []
