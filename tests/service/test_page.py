"""The what-if page in a real browser: Debian's chromium driven by playwright. The tests
load the page, scrub a drive, move a feature, and check every number shown against
``/explain``'s answer for the same request."""

from __future__ import annotations

import shutil
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from analyzer.cli import free_port

pytestmark = [pytest.mark.xdist_group("browser"), pytest.mark.slow]  # chromium

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
BROWSER_ARGS = [
    "--no-sandbox",  # root in a container
    "--use-gl=angle",  # software GL for Rerun's web viewer (wgpu on WebGL2)
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]


def _wait_until_up(url: str, tries: int = 200) -> None:
    """Poll ``url`` until it answers 200 (a server starting in another thread or process)."""
    for _ in range(tries):
        try:
            if httpx.get(url).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.05)


def _serve(folder: Path, **settings) -> tuple[str, object, threading.Thread]:
    import uvicorn

    from service.main import create_app
    from service.settings import Settings

    port = free_port()
    app = create_app(Settings(analysis=folder, compute="inline", **settings))
    srv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    t = threading.Thread(target=srv.run, daemon=True)
    t.start()
    url = f"http://127.0.0.1:{port}"
    _wait_until_up(f"{url}/healthz")
    return url, srv, t


@pytest.fixture(scope="module")
def server(analysis_dir: Path) -> Iterator[str]:
    url, srv, t = _serve(analysis_dir)
    yield url
    srv.should_exit = True
    t.join(10)


@pytest.fixture(scope="module")
def browser():
    assert CHROMIUM, (
        "chromium is not installed: `make install` installs it (apt-get install chromium)"
    )
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=BROWSER_ARGS)
        yield b
        b.close()


def _shown_q(page) -> dict[str, float]:
    return page.eval_on_selector_all(
        "#q tr",
        "rows => Object.fromEntries(rows.map(r => [r.dataset.action, "
        "Number(r.querySelector('.q').dataset.value)]))",
    )


def _shown_phi(page) -> dict[str, float]:
    return page.eval_on_selector_all(
        "#waterfall g.phi",
        "gs => Object.fromEntries(gs.map(g => [g.dataset.feature, Number(g.dataset.value)]))",
    )


def _wait_for(page, expected_q: dict[str, float]) -> None:
    page.wait_for_function(
        "q => [...document.querySelectorAll('#q tr')].every(r => "
        "Number(r.querySelector('.q').dataset.value) === q[r.dataset.action])",
        arg=expected_q,
        timeout=15_000,
    )


def test_page_is_served_with_a_strict_csp(server: str) -> None:
    r = httpx.get(f"{server}/")
    assert r.status_code == 200 and "text/html" in r.headers["content-type"]
    csp = r.headers["content-security-policy"]
    assert "default-src 'none'" in csp and "script-src 'self'" in csp and "http" not in csp
    assert '<script src="/static/app.js"' in r.text and "cdn" not in r.text.lower()
    assert httpx.get(f"{server}/static/app.js").status_code == 200
    assert httpx.get(f"{server}/static/../manifest.json").status_code == 404


def test_scrub_a_drive_and_the_numbers_are_explains(server: str, browser) -> None:
    page = browser.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{server}/")
    page.wait_for_selector("body[data-ready='1']", timeout=30_000)
    drive = page.eval_on_selector("#drive", "s => s.value")
    want = httpx.post(f"{server}/explain", json={"drive": drive, "step": 0}).json()
    _wait_for(page, want["q_values"])
    assert _shown_phi(page) == pytest.approx(want["shap"][want["action"]], abs=0)
    assert page.text_content("#chosen") == f"The DQN chooses {want['action']}."
    # the rules as merged intervals, each raw path behind a closed toggle
    forest, viper = want["surrogate"], want["surrogate"]["viper"]
    assert page.text_content("#rule-forest .rule-text") == (
        f"Forest (tree 0 of the vote): {forest['text']}"
    )
    assert page.text_content("#rule-viper .rule-text") == (
        f"VIPER tree (this rule decides): {viper['text']}"
    )
    assert " = " not in forest["text"] and " m/s" in forest["text"]
    assert page.text_content("#rule-forest details span") == forest["raw_text"]
    assert page.text_content("#rule-viper details span") == viper["raw_text"]
    assert not page.is_visible("#rule-forest details span")
    page.click("#rule-forest summary")
    assert page.is_visible("#rule-forest details span")
    assert page.locator("#scene rect").count() >= 2  # the ego and at least one other car
    # scrub to step 5
    page.eval_on_selector("#step", "e => { e.value = 5; e.dispatchEvent(new Event('input')); }")
    want5 = httpx.post(f"{server}/explain", json={"drive": drive, "step": 5}).json()
    _wait_for(page, want5["q_values"])
    assert _shown_phi(page) == want5["shap"][want5["action"]]
    assert page.text_content("#rule-forest .rule-text").endswith(want5["surrogate"]["text"])
    assert page.text_content("#rule-forest details span") == want5["surrogate"]["raw_text"]
    assert page.is_visible("#rule-forest details span")  # still open, as the reader left it
    assert page.text_content("#step-label").startswith("5 /")
    assert not errors, errors


def _branch_rows(page) -> dict[str, dict]:
    return page.eval_on_selector_all(
        "#branches tbody tr",
        "rows => Object.fromEntries(rows.map(r => [r.dataset.action, {"
        "crashed: r.dataset.crashed === 'true', "
        "rtg: Number(r.querySelector('.rtg').dataset.value), "
        "crash: r.querySelector('.crash').textContent, "
        "recorded: r.classList.contains('recorded')}]))",
    )


def test_a_crashed_drive_shows_what_would_have_happened(server: str, browser) -> None:
    """The crash and its critical decision are marked on the scrubber; at the critical
    step the page shows each action's replayed outcome and the outcome Shapley bars, the
    numbers of ``/explain``; a step nobody branched, and a what-if, show none."""
    (crash,) = httpx.get(f"{server}/crashes").json()
    drive = crash["drive"]
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{server}/")
    page.wait_for_selector("body[data-ready='1']", timeout=30_000)
    page.select_option("#drive", drive)
    page.wait_for_selector("#step-marks .mark.critical", timeout=15_000)
    marks = page.eval_on_selector_all(
        "#step-marks .mark", "gs => gs.map(g => [g.classList[1], Number(g.dataset.step)])"
    )
    assert sorted(marks) == [["crash", crash["crash_step"]], ["critical", 0]]
    # the marks sit under the scrubber, the crash at its right end, the critical step left
    box = page.locator("#step").bounding_box()
    xs = {k: page.locator(f"#step-marks .mark.{k}").bounding_box() for k in ("crash", "critical")}
    assert xs["critical"]["x"] < box["x"] + 30 < box["x"] + box["width"] - 30 < xs["crash"]["x"]
    assert "Slower or Idle would have avoided the crash" in page.text_content("#crash-note")
    # to the last step and back to step 0, the critical decision
    last = crash["crash_step"]
    page.eval_on_selector(
        "#step", f"e => {{ e.value = {last}; e.dispatchEvent(new Event('input')); }}"
    )
    page.wait_for_function(
        f"() => document.querySelector('#step-label').textContent.startsWith('{last} /')"
    )
    page.eval_on_selector("#step", "e => { e.value = 0; e.dispatchEvent(new Event('input')); }")
    want = httpx.post(f"{server}/explain", json={"drive": drive, "step": 0}).json()
    _wait_for(page, want["q_values"])
    page.wait_for_function(
        "v => [...document.querySelectorAll('#branches .rtg')].some(td => "
        "Number(td.dataset.value) === v)",
        arg=want["outcomes"]["branches"]["Slower"]["return_to_go"],
        timeout=15_000,
    )
    shown = _branch_rows(page)
    assert {a: r["crashed"] for a, r in shown.items()} == {
        "Slower": False,
        "Idle": False,
        "Faster": True,
    }
    for a, r in shown.items():
        b = want["outcomes"]["branches"][a]
        assert r["rtg"] == b["return_to_go"] and r["recorded"] == b["recorded"]
    assert shown["Faster"]["crash"] == f"crash after step {last}"
    assert shown["Slower"]["crash"] == "no crash"
    assert page.is_visible("#outcome-bars") and page.is_visible("#waterfall")
    bars = page.eval_on_selector_all(
        "#outcome-bars g.outcome-phi",
        "gs => Object.fromEntries(gs.map(g => [g.dataset.player, Number(g.dataset.value)]))",
    )
    assert bars == want["outcomes"]["shapley"]["outcome_shap"] and bars["d"] < 0
    assert page.locator("#outcome-bars g.crash-phi").count() == len(bars)
    # a what-if: nothing was replayed from that state
    page.eval_on_selector(
        "#sliders input[data-feature='d']",
        "e => { e.value = 40; e.dispatchEvent(new Event('input')); }",
    )
    page.wait_for_selector("body.whatif", timeout=15_000)
    page.wait_for_selector("#outcomes", state="hidden", timeout=15_000)
    assert not page.is_visible("#outcome-shap")
    # a drive without a crash: no marks, no table
    other = next(d["id"] for d in httpx.get(f"{server}/drives").json() if not d["collision"])
    page.select_option("#drive", other)
    page.wait_for_function(
        "() => !document.body.classList.contains('whatif') && "
        "document.querySelectorAll('#step-marks .mark').length === 0"
    )
    rec = httpx.post(f"{server}/explain", json={"drive": other, "step": 0}).json()
    _wait_for(page, rec["q_values"])
    assert not page.is_visible("#outcomes") and not page.is_visible("#crash-note")
    assert not errors, errors
    page.close()


def test_move_a_feature_then_reset(server: str, browser) -> None:
    page = browser.new_page()
    page.goto(f"{server}/")
    page.wait_for_selector("body[data-ready='1']", timeout=30_000)
    # the features that never vary in the recording get a note, not a slider
    model = httpx.get(f"{server}/model").json()
    assert model["constant_features"] == {"ego_vy": 0.0, "front_vy": 0.0}
    sliders = page.eval_on_selector_all(
        "#sliders input[type=range]", "xs => xs.map(x => x.dataset.feature)"
    )
    assert sliders == [f for f in model["features"] if f not in model["constant_features"]]
    notes = page.eval_on_selector_all(
        "#sliders output.constant",
        "xs => Object.fromEntries(xs.map(x => [x.dataset.feature, x.textContent]))",
    )
    assert notes == {f: "constant in the recording: 0.00 m/s" for f in ("ego_vy", "front_vy")}
    page.eval_on_selector(
        "#sliders input[data-feature='d']",
        "e => { e.value = 4; e.dispatchEvent(new Event('input')); }",
    )
    page.wait_for_selector("body.whatif", timeout=15_000)
    sent = page.eval_on_selector_all(
        "#sliders input",
        "xs => Object.fromEntries(xs.map(x => [x.dataset.feature, Number(x.value)]))",
    )
    assert sent["d"] == 4
    want = httpx.post(f"{server}/explain", json={"state": sent}).json()
    _wait_for(page, want["q_values"])
    assert _shown_phi(page) == want["shap"][want["action"]]
    # why not another action?
    other = next(a for a in want["q_values"] if a != want["action"])
    page.select_option("#contrast", other)
    contrast = httpx.post(f"{server}/explain", json={"state": sent, "contrast": other}).json()
    page.wait_for_function(
        "t => document.querySelector('#contrast-text').textContent.includes(t)",
        arg=f"{contrast['contrast']['q_difference']:.4f}",
        timeout=15_000,
    )
    page.click("#reset")
    page.wait_for_function("() => !document.body.classList.contains('whatif')")
    drive = page.eval_on_selector("#drive", "s => s.value")
    rec = httpx.post(f"{server}/explain", json={"drive": drive, "step": 0, "contrast": other})
    _wait_for(page, rec.json()["q_values"])


def _stop_group(proc) -> None:
    """SIGTERM the process group started with ``start_new_session``, and wait for it."""
    import os
    import signal
    import subprocess

    try:
        os.killpg(proc.pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)


def _recording_on_screen(page, path: Path, timeout: float = 150.0) -> int:
    """Pixels of Q(Faster)'s line colour on screen: the recording's own colour, which
    Rerun's welcome page does not show (0 measured there). Screenshots are taken every few
    seconds until the drive shows, or ``timeout``: software GL on a busy 2-core machine
    can take a minute to draw the first frames."""
    import matplotlib.image as mpimg
    import numpy as np

    from analyzer.colors import action_colors

    faster = np.array(action_colors(["Slower", "Idle", "Faster"])["Faster"][:3])
    deadline = time.monotonic() + timeout
    near = 0
    from playwright.sync_api import Error

    while True:
        try:
            page.screenshot(path=str(path), timeout=180_000)
            pixels = (mpimg.imread(path)[..., :3] * 255).astype(int)
            near = int((np.abs(pixels - faster).sum(axis=2) < 40).sum())
        except Error:  # "Unable to capture screenshot" while the GPU process is busy
            near = 0
        if near > 300 or time.monotonic() > deadline:
            return near
        page.wait_for_timeout(3_000)


def test_the_viewer_link_stays_on_loopback(server: str, browser) -> None:
    """``?viewer=`` takes a port number only; anything else falls back to 9090, so that
    ``?viewer=@evil.example`` cannot make the link another host's."""
    from urllib.parse import urlsplit

    page = browser.new_page()
    asked = {"@evil.example": 9090, "9091": 9091, "65536": 9090, "0": 9090, "1@evil.example": 9090}
    for viewer, port in asked.items():
        page.goto(f"{server}/?viewer={viewer}")
        page.wait_for_selector("body[data-ready='1']", timeout=30_000)
        link = urlsplit(page.get_attribute("#rerun-link", "href"))
        assert (link.scheme, link.hostname, link.port) == ("http", "127.0.0.1", port), viewer
    page.close()


def test_the_pages_link_opens_the_drive_in_the_web_viewer(
    server: str, browser, tmp_path: Path
) -> None:
    """The page links to a loopback web viewer with ``?url=`` this service's timeline; the
    service shares the timeline with loopback origins only."""
    import subprocess

    from analyzer.cli import serve_web_command

    port = free_port()
    proc = subprocess.Popen(
        serve_web_command(port, free_port()),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # the rerun script runs a binary: stop them both
    )
    try:
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        page.goto(f"{server}/?viewer={port}")
        page.wait_for_selector("body[data-ready='1']", timeout=30_000)
        link = page.get_attribute("#rerun-link", "href")
        drive = page.eval_on_selector("#drive", "s => s.value")
        assert link.startswith(f"http://127.0.0.1:{port}/?url=") and drive in link
        r = httpx.get(
            f"{server}/drives/{drive}/timeline.rrd", headers={"Origin": "http://evil.example"}
        )
        assert "access-control-allow-origin" not in r.headers
        r = httpx.get(
            f"{server}/drives/{drive}/timeline.rrd", headers={"Origin": f"http://127.0.0.1:{port}"}
        )
        assert r.headers["access-control-allow-origin"] == f"http://127.0.0.1:{port}"
        _wait_until_up(f"http://127.0.0.1:{port}/")
        viewer = browser.new_page(viewport={"width": 1400, "height": 900})
        page.close()  # one WebGL page at a time: software GL is slow enough
        viewer.goto(link)
        near = _recording_on_screen(viewer, tmp_path / "viewer.png")
        viewer.close()
        assert near > 300, f"the drive is not on screen ({near} pixels of Q(Faster)'s colour)"
    finally:
        _stop_group(proc)


def test_the_rerun_web_viewer_loads_a_drive(analysis_dir: Path, browser) -> None:
    """``shapdrive view --web`` prints the URL that loads the drive; Rerun's web viewer
    renders it in headless chromium with software GL (the recording's own colours are on
    screen, which the welcome page does not have)."""
    import subprocess
    import sys

    exe = Path(sys.executable).with_name("shapdrive")
    port = free_port()
    proc = subprocess.Popen(
        [str(exe), "view", str(analysis_dir), "--web", "--port", str(port)],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        start_new_session=True,  # shapdrive, the rerun script and its binary: stop them all
    )
    try:
        lines = [proc.stdout.readline() for _ in range(2)]
        url = next(line.split("open: ", 1)[1].strip() for line in lines if "open: " in line)
        assert url.startswith(f"http://127.0.0.1:{port}/?url=rerun%2Bhttp")
        assert "9876" not in url  # a free gRPC port, not the fixed one
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        _wait_until_up(f"http://127.0.0.1:{port}/")
        page.goto(url)
        near = _recording_on_screen(page, analysis_dir.parent / "viewer.png")
        page.close()
        assert near > 300, f"the recording is not on screen ({near} pixels of Q(Faster)'s colour)"
    finally:
        _stop_group(proc)


def test_with_an_api_key_the_page_asks_for_it(analysis_dir: Path, browser) -> None:
    url, srv, t = _serve(analysis_dir, api_key="s3cret-key")
    try:
        assert httpx.get(f"{url}/").status_code == 200  # the page itself holds no data
        assert httpx.get(f"{url}/model").status_code == 401
        page = browser.new_page()
        page.goto(f"{url}/")
        page.wait_for_selector("#keyform:not([hidden])", timeout=15_000)
        page.fill("#key", "s3cret-key")
        page.click("#keyform button")
        page.wait_for_selector("body[data-ready='1']", timeout=30_000)
        drive = page.eval_on_selector("#drive", "s => s.value")
        want = httpx.post(
            f"{url}/explain",
            json={"drive": drive, "step": 0},
            headers={"X-API-Key": "s3cret-key"},
        ).json()
        _wait_for(page, want["q_values"])
    finally:
        srv.should_exit = True
        t.join(10)


def test_the_page_works_for_another_scenario(tmp_path: Path, browser) -> None:
    """cut-in-v0: 12 features on 3 lanes, the shipped DQN; the page's sliders, names and
    numbers come from that analysis alone."""
    from analyzer.pipeline import AnalyzeConfig, analyze
    from recorder.record import RecordConfig, record

    root = Path(__file__).resolve().parents[2]
    record(
        RecordConfig(
            model=root / "data" / "models" / "dqn_cut_in.zip", out=tmp_path / "d", drives=2
        )
    )
    folder = analyze(
        AnalyzeConfig(
            inputs=(tmp_path / "d",),
            out=tmp_path / "a",
            background="10",
            closed_loop_episodes=0,
            timelines="none",
        )
    )
    url, srv, t = _serve(folder)
    try:
        model = httpx.get(f"{url}/model").json()
        page = browser.new_page()
        page.goto(f"{url}/")
        page.wait_for_selector("body[data-ready='1']", timeout=30_000)
        labels = page.eval_on_selector_all(
            "#sliders label span", "xs => xs.map(x => x.textContent)"
        )
        units = {s["name"]: s["unit"] for s in model["feature_specs"]}
        assert labels == [f"{f} [{units[f]}]" if units[f] else f for f in model["features"]]
        assert len(labels) == 12
        drive = page.eval_on_selector("#drive", "s => s.value")
        want = httpx.post(f"{url}/explain", json={"drive": drive, "step": 0}).json()
        _wait_for(page, want["q_values"])
        assert set(_shown_phi(page)) == set(model["features"])
        assert page.locator("#scene rect").count() >= 2
    finally:
        srv.should_exit = True
        t.join(10)


def _offline(browser, server: str):
    """A page that reaches only ``server``: any other request is aborted and listed, and
    so is every Content-Security-Policy violation."""
    page = browser.new_page()
    outside: list[str] = []

    def route(r) -> None:
        if r.request.url.startswith(f"{server}/"):
            r.continue_()
        else:
            outside.append(r.request.url)
            r.abort()

    page.route("**/*", route)
    page.add_init_script(
        "window.__csp = []; document.addEventListener('securitypolicyviolation', "
        "e => window.__csp.push(e.violatedDirective + ' ' + e.blockedURI));"
    )
    return page, outside


def _operation_ids(server: str) -> set[str]:
    spec = httpx.get(f"{server}/openapi.json").json()
    return {op["operationId"] for item in spec["paths"].values() for op in item.values()}


def test_swagger_ui_renders_and_runs_offline(server: str, browser) -> None:
    """``/docs`` with no network: every operation listed, and "Try it out" works."""
    page, outside = _offline(browser, server)
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{server}/docs")
    page.wait_for_selector(".opblock", timeout=30_000)
    ids = page.eval_on_selector_all(".opblock", "xs => xs.map(x => x.id)")
    spec = httpx.get(f"{server}/openapi.json").json()
    want = {
        f"operations-{op['tags'][0]}-{op['operationId']}"
        for item in spec["paths"].values()
        for op in item.values()
    }
    assert set(ids) == want and len(ids) == len(_operation_ids(server))
    op = "#operations-meta-healthz_healthz_get"
    page.click(f"{op} .opblock-summary")
    page.click(f"{op} .try-out__btn")
    page.click(f"{op} .execute")
    status = page.wait_for_selector(
        f"{op} .live-responses-table tr.response .response-col_status", timeout=15_000
    )
    assert status.text_content().strip() == "200"
    body = page.text_content(f"{op} .live-responses-table tr.response .response-col_description")
    assert httpx.get(f"{server}/healthz").json()["analysis_id"] in body
    assert page.evaluate("window.__csp") == []  # its CSP allows what it runs, no more
    assert outside == [] and not errors, (outside, errors)
    page.close()


def test_redoc_renders_offline(server: str, browser) -> None:
    """``/redoc`` with no network: every operation has its section. The one thing its
    CSP blocks is Redoc's logo from Redocly's CDN, which then hides itself."""
    page, outside = _offline(browser, server)
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{server}/redoc")
    page.wait_for_selector("[data-section-id^='operation/']", timeout=30_000)
    sections = page.eval_on_selector_all(
        "[data-section-id^='operation/']", "xs => xs.map(x => x.dataset.sectionId)"
    )
    assert {s.removeprefix("operation/") for s in sections} == _operation_ids(server)
    page.wait_for_function("() => window.__csp.length > 0", timeout=15_000)
    assert page.evaluate("window.__csp") == ["img-src https://cdn.redoc.ly/redoc/logo-mini.svg"]
    page.wait_for_selector("img[alt='redocly logo']", state="detached", timeout=15_000)
    assert outside == [] and not errors, (outside, errors)
    page.close()


# -- the Analysis view (#summary) -----------------------------------------------------------


def _watch(page) -> list[str]:
    """Everything that would show in Chromium's console as an error: console errors and
    warnings, uncaught exceptions, failed requests and answers of 400 or more."""
    found: list[str] = []
    page.on(
        "console",
        lambda m: found.append(f"{m.type}: {m.text}") if m.type in ("error", "warning") else None,
    )
    page.on("pageerror", lambda e: found.append(f"pageerror: {e}"))
    page.on("requestfailed", lambda r: found.append(f"failed: {r.url}"))
    page.on("response", lambda r: found.append(f"{r.status}: {r.url}") if r.status >= 400 else None)
    return found


def _tables(folder: Path) -> dict:
    import json

    import pyarrow.parquet as pq

    read = lambda name: pq.read_table(folder / name).to_pandas()  # noqa: E731
    return {
        "steps": read("steps.parquet"),
        "importance": read("importance.parquet"),
        "interactions": read("interactions.parquet"),
        "fidelity": json.loads((folder / "fidelity.json").read_text()),
        "faithfulness": json.loads((folder / "faithfulness.json").read_text()),
    }


def _mean_abs_interactions(t: dict, action: str, features: list[str]) -> list[list[float]]:
    """Mean |interaction| over every step (the figure sample of this analysis)."""
    inter = t["interactions"][t["interactions"].explained_action == action]
    assert len(inter) == len(t["steps"])
    return [[float(inter[f"{i}__{j}"].abs().mean()) for j in features] for i in features]


def _open_summary(browser, server: str):
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    found = _watch(page)
    page.goto(f"{server}/#summary")
    page.wait_for_selector("body[data-summary-ready='1']", timeout=30_000)
    page.wait_for_selector("#dependence[data-ready='1']", timeout=15_000)
    return page, found


def _shown_numbers(page) -> list[list]:
    return page.eval_on_selector_all(
        "#summary-view [data-digits]",
        "xs => xs.map(x => [x.dataset.value, Number(x.dataset.digits), x.textContent])",
    )


def test_every_number_on_the_summary_view_is_the_tables(
    server: str, browser, analysis_dir: Path
) -> None:
    """Each number of the Analysis view, read from the DOM, against the Parquet and JSON
    files read here; and each is shown as its value rounded to the digits shown."""
    t = _tables(analysis_dir)
    page, found = _open_summary(browser, server)
    assert page.is_visible("#summary-view") and not page.is_visible("#drive-view")
    numbers = _shown_numbers(page)
    assert len(numbers) > 80
    for value, digits, text in numbers:
        assert text == ("–" if value == "" else f"{float(value):.{digits}f}"), (value, text)
    # importance: every (action, feature) of importance.parquet, exactly
    shown = page.eval_on_selector_all(
        "#importance g.imp",
        "gs => gs.map(g => [g.dataset.action, g.dataset.feature, "
        "Number(g.querySelector('.v').dataset.value)])",
    )
    want = [[r.action, r.feature, r.mean_abs_shap] for r in t["importance"].itertuples()]
    assert sorted(shown) == sorted(want)
    # the interaction matrix of the chosen action, then of another
    features = list(dict.fromkeys(t["importance"].feature))

    def matrix() -> list[list[float]]:
        cells = page.eval_on_selector_all(
            "#interactions g.cell",
            "gs => gs.map(g => [g.dataset.row, g.dataset.col, "
            "Number(g.querySelector('text').dataset.value)])",
        )
        got = {(r, c): v for r, c, v in cells}
        return [[got[(i, j)] for j in features] for i in features]

    assert page.eval_on_selector("#sum-action", "s => s.value") == "Faster"  # Fig. 5's
    for action in ("Faster", "Slower"):
        page.select_option("#sum-action", action)
        page.wait_for_function(
            "a => document.querySelector('#int-title').textContent === `Q(${a})`", arg=action
        )
        want_m = _mean_abs_interactions(t, action, features)
        flat = [v for row in want_m for v in row]
        assert [v for row in matrix() for v in row] == pytest.approx(flat, rel=1e-12, abs=0)
    # fidelity, open and closed loop, as fidelity.json
    f = t["fidelity"]
    rows = page.eval_on_selector_all(
        "#fidelity tbody tr",
        "rs => Object.fromEntries(rs.map(r => [r.dataset.policy, Object.fromEntries("
        "[...r.querySelectorAll('td[data-field]')].map(td => [td.dataset.field, "
        "td.dataset.value === '' ? null : Number(td.dataset.value)]))]))",
    )
    assert rows["forest"]["open_loop_accuracy"] == f["open_loop"]["accuracy"]
    assert rows["VIPER tree"]["open_loop_accuracy"] == f["viper"]["open_loop"]["accuracy"]
    assert rows["DQN"]["open_loop_accuracy"] is None
    for name, closed in (
        ("DQN", f["closed_loop"]["dqn"]),
        ("forest", f["closed_loop"]["surrogate"]),
        ("VIPER tree", f["viper"]["closed_loop"]["viper"]),
    ):
        for k in ("agreement", "collision_rate", "mean_return", "mean_speed"):
            assert rows[name][k] == closed[k], (name, k)
    # the faithfulness curves and means, as faithfulness.json
    dots = page.eval_on_selector_all(
        "#faith-curves circle.faith",
        "cs => cs.map(c => [c.dataset.order, c.dataset.kind, Number(c.dataset.k), "
        "Number(c.dataset.value)])",
    )
    curves = t["faithfulness"]["curves"]
    assert sorted(dots) == sorted(
        [o, kind, k, v]
        for o, c in curves.items()
        for kind, ys in c.items()
        for k, v in enumerate(ys)
    )
    means = page.eval_on_selector_all(
        "#faith-means tbody tr",
        "rs => Object.fromEntries(rs.map(r => [r.dataset.metric, "
        "Number(r.querySelector('td[data-field=mean]').dataset.value)]))",
    )
    assert means == {k: v["mean"] for k, v in t["faithfulness"]["means"].items()}
    named = page.eval_on_selector_all(
        "#faith-means tbody tr",
        "rs => Object.fromEntries(rs.map(r => [r.dataset.metric, "
        "[r.querySelector('th').textContent, r.querySelector('td.meaning').textContent]]))",
    )
    assert named["aim"][0] == "AIM, accuracy with the important features removed"
    assert named["deletion_aopc_forest"][0] == "Deletion AOPC (forest's order)"
    assert named["pgi"][1].startswith("mean |change of Q(a)| with noise on the top k")
    assert all(words != key and meaning for key, (words, meaning) in named.items())
    for key in ("new_metric", "new_metric_shap"):  # a key the page does not know: as it is
        assert page.evaluate("k => metricWords(k)", key) == [key, ""]
    # the drives and their outcomes, as steps.parquet
    per = t["steps"].groupby("drive")
    counts = {
        i: page.eval_on_selector(f"#{i}", "e => e.dataset.value")
        for i in ("count-drives", "count-collisions")
    }
    assert counts == {
        "count-drives": str(per.ngroups),
        "count-collisions": str(int(per.collision.last().sum())),
    }
    listed = page.eval_on_selector_all(
        "#drive-list tbody tr",
        "rs => rs.map(r => [r.dataset.id, r.dataset.collision === 'true', "
        "Number(r.querySelector('[data-field=steps]').dataset.value), "
        "Number(r.querySelector('[data-field=return]').dataset.value)])",
    )
    ids = sorted(per.groups)[:20]
    assert [d[0] for d in listed] == ids
    for d, collision, steps, ret in listed:
        assert collision == bool(per.collision.last()[d]) and steps == per.size()[d]
        assert ret == pytest.approx(per.reward.sum()[d], rel=1e-12)
    page.check("#drives-crashed")
    page.wait_for_function(
        "() => document.querySelector('#drive-list tbody tr[data-collision=true]')"
    )
    crashed = page.eval_on_selector_all("#drive-list tbody tr", "rs => rs.map(r => r.dataset.id)")
    assert crashed == sorted(per.collision.last()[lambda c: c].index)
    # a drive of the list opens in the drive view
    page.click(f"#drive-list tbody tr[data-id='{crashed[0]}']")
    page.wait_for_function("() => location.hash === '#drive'")
    assert page.is_visible("#drive-view") and not page.is_visible("#summary-view")
    page.wait_for_function(
        "n => document.querySelector('#step-label').textContent === `0 / ${n - 1}`",
        arg=int(per.size()[crashed[0]]),
        timeout=15_000,
    )
    assert page.eval_on_selector("#drive", "s => s.value") == crashed[0]
    assert found == [], found
    page.close()


def test_the_dependence_view_switches_feature_and_action(
    server: str, browser, analysis_dir: Path
) -> None:
    """Choosing a feature and an action redraws the dependence plot with those steps'
    values and SHAP values (steps.parquet), coloured by the feature's strongest
    interaction (interactions.parquet, as Fig. 5 picks it); hovering names the values."""
    import numpy as np

    from analyzer.figures import strongest_interaction

    t = _tables(analysis_dir)
    steps = t["steps"].set_index(["drive", "step"])
    features = list(dict.fromkeys(t["importance"].feature))
    page, found = _open_summary(browser, server)
    for feature, action in (("d", "Idle"), ("ego_vx", "Idle"), ("ego_vx", "Slower")):
        page.select_option("#dep-feature", feature)
        page.select_option("#sum-action", action)
        page.wait_for_selector(
            f"#dependence[data-feature='{feature}'][data-action='{action}'][data-ready='1']",
            timeout=15_000,
        )
        points = page.eval_on_selector_all(
            "#dependence circle.point",
            "cs => cs.map(c => [c.dataset.drive, Number(c.dataset.step), "
            "Number(c.dataset.value), Number(c.dataset.shap), Number(c.dataset.colour)])",
        )
        assert len(points) == min(2000, len(steps))
        inter = t["interactions"][t["interactions"].explained_action == action]
        arr = np.stack(
            [inter[[f"{i}__{j}" for j in features]].to_numpy() for i in features], axis=1
        )
        j = strongest_interaction(arr, features.index(feature))
        colour = features[j]
        assert page.eval_on_selector("#dependence", "s => s.dataset.colour") == colour
        at = steps.loc[[(d, s) for d, s, *_ in points]]
        assert [p[2] for p in points] == at[feature].tolist()
        assert [p[3] for p in points] == at[f"shap_{action}_{feature}"].tolist()
        assert [p[4] for p in points] == at[colour].tolist()
        title = page.text_content("#dependence circle.point title")
        d, s, v, phi, c = points[0]
        assert f"{feature} = {v:.3f}" in title and f"SHAP {phi:.4f}" in title
        assert f"{colour} = {c:.3f}" in title and f"drive {d}, step {s}" in title
        assert page.text_content("#dep-title") == f"{feature} for Q({action})"
    # a point opens its drive at its step
    d, s = points[5][0], points[5][1]
    page.dispatch_event(f"#dependence circle.point[data-drive='{d}'][data-step='{s}']", "click")
    page.wait_for_function(
        "s => document.querySelector('#step-label').textContent.startsWith(`${s} /`)",
        arg=s,
        timeout=15_000,
    )
    assert page.eval_on_selector("#drive", "e => e.value") == d
    assert found == [], found
    page.close()


def test_no_view_logs_a_console_error(server: str, browser) -> None:
    """The drive view, the Analysis view and back: nothing in the console, no failed
    request (the icon included: /favicon.ico used to answer 404)."""
    page = browser.new_page()
    found = _watch(page)
    icons: list[tuple[str, int]] = []
    page.on("response", lambda r: icons.append((r.url, r.status)) if "favicon" in r.url else None)
    page.goto(f"{server}/")
    page.wait_for_selector("body[data-ready='1']", timeout=30_000)
    page.click("#tab-summary")
    page.wait_for_selector("body[data-summary-ready='1']", timeout=30_000)
    page.select_option("#dep-feature", "front_vx")
    page.wait_for_selector("#dependence[data-feature='front_vx'][data-ready='1']", timeout=15_000)
    page.click("#tab-drive")
    page.wait_for_selector("#drive-view:not([hidden])")
    page.eval_on_selector("#step", "e => { e.value = 3; e.dispatchEvent(new Event('input')); }")
    page.wait_for_function(
        "() => document.querySelector('#step-label').textContent.startsWith('3 /')"
    )
    page.wait_for_timeout(500)  # late requests (the icon) would land here
    assert found == [], found
    assert icons and all(status == 200 for _, status in icons), icons
    r = httpx.get(f"{server}/favicon.ico")
    assert r.status_code == 200 and r.headers["content-type"].startswith("image/svg+xml")
    page.close()


def test_the_summary_view_of_an_analysis_without_interactions(
    analysis_dir: Path, tmp_path: Path, browser
) -> None:
    """Sampled values without groups have no interactions: the view says so, draws the
    dependence points uncoloured, and logs nothing."""
    import json

    folder = tmp_path / "sampled"
    shutil.copytree(analysis_dir, folder, ignore=shutil.ignore_patterns("timelines"))
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["shap"]["interaction_players"] = manifest["shap"]["interactions_table"] = None
    (folder / "manifest.json").write_text(json.dumps(manifest))
    url, srv, t = _serve(folder)
    try:
        page, found = _open_summary(browser, url)
        assert "none: sampled values without groups" in page.text_content("#int-note")
        assert page.locator("#interactions g.cell").count() == 0
        assert page.eval_on_selector("#dependence", "s => s.dataset.colour") == ""
        assert "no interaction to colour by" in page.text_content("#dep-note")
        assert page.locator("#dependence circle.point[data-colour]").count() == 0
        assert page.locator("#dependence circle.point").count() == manifest["steps"]
        assert found == [], found
        page.close()
    finally:
        srv.should_exit = True
        t.join(10)
