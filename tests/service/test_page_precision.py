"""The what-if page of a sampled analysis, in a real browser (as ``test_page.py``): each
SHAP bar reads ``+0.123 ± 0.004``, the value and standard error of ``/explain``'s
answer, and a what-if asked with an SE target the analysis cannot reach says so."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.service.test_page import BROWSER_ARGS, CHROMIUM, _serve, _wait_for

pytestmark = [pytest.mark.xdist_group("browser"), pytest.mark.slow]  # chromium

SHOWN = re.compile(r"^([+-]\d+\.(\d{3,6})) ± (\d+\.\d{3,6})$")


@pytest.fixture(scope="module")
def server(sampled_dir: Path) -> Iterator[str]:
    url, srv, t = _serve(sampled_dir)
    yield url
    srv.should_exit = True  # type: ignore[attr-defined]
    t.join(10)


@pytest.fixture(scope="module")
def page(server: str):
    assert CHROMIUM, "chromium is not installed: `make install` installs it"
    from playwright.sync_api import sync_playwright  # lazy: only these tests drive it

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=BROWSER_ARGS)
        page = b.new_page()
        page.goto(f"{server}/")
        page.wait_for_selector("body[data-ready='1']", timeout=30_000)
        yield page
        b.close()


def _bars(page) -> dict[str, tuple[str, str]]:
    """Each feature's bar: (its label, its tooltip)."""
    return page.eval_on_selector_all(
        "#waterfall g.phi",
        "gs => Object.fromEntries(gs.map(g => [g.dataset.feature, "
        "[g.querySelectorAll('text')[1].textContent, g.querySelector('title').textContent]]))",
    )


def _check_bars(page, answer: dict) -> None:
    phi, se = answer["shap"][answer["action"]], answer["shap_se"][answer["action"]]
    bars = _bars(page)
    assert set(bars) == set(phi)
    for f, (label, tooltip) in bars.items():
        m = SHOWN.match(label)
        assert m, label
        half = 0.5 * 10.0 ** -len(m.group(2))  # the rounding of the decimals shown
        assert abs(float(m.group(1)) - phi[f]) <= half + 1e-12
        assert abs(float(m.group(3)) - se[f]) <= half + 1e-12
        assert float(m.group(3)) > 0 or se[f] < half  # an SE never shows as 0 unless it is
        assert tooltip.startswith(f"{f}: {label}")


def test_a_recorded_steps_bars_show_each_value_and_its_se(server: str, page) -> None:
    drive = page.eval_on_selector("#drive", "s => s.value")
    want = httpx.post(f"{server}/explain", json={"drive": drive, "step": 0}).json()
    _wait_for(page, want["q_values"])
    _check_bars(page, want)
    assert page.text_content("#shap-note").startswith("Sampled values ± their standard errors")
    assert page.is_visible("#precision")


def test_a_what_if_with_an_unreachable_target_says_so(server: str, page) -> None:
    page.fill("#target-se", "1e-12")
    page.eval_on_selector(
        "#sliders input[data-feature='d']",
        "e => { e.value = 30; e.dispatchEvent(new Event('input')); }",
    )
    page.wait_for_selector("#shap-note.warn", timeout=15_000)
    sent = page.eval_on_selector_all(
        "#sliders input",
        "xs => Object.fromEntries(xs.map(x => [x.dataset.feature, Number(x.value)]))",
    )
    want = httpx.post(f"{server}/explain", json={"state": sent, "target_se": 1e-12}).json()
    assert want["reached"] is False
    _wait_for(page, want["q_values"])
    _check_bars(page, want)
    assert page.text_content("#shap-note") == f"Not as precise as asked: {want['warning']}."
