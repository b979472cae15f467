"""``GET /drives/{id}/scene`` with vehicle ids and values, and the page's scene coloured by
them in Chromium: the values equal ``vehicles.parquet``, the colours follow their signs and
order, and an older recording's scene still draws, by role."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from fastapi.testclient import TestClient

from analyzer.colors import diverging
from service.main import create_app
from service.settings import Settings
from tests.service.test_page import _serve, browser  # noqa: F401 (a fixture)

pytestmark = pytest.mark.xdist_group("browser")


@pytest.fixture(scope="module")
def client(vehicles_analysis_dir: Path) -> Iterator[TestClient]:
    settings = Settings(analysis=vehicles_analysis_dir, compute="inline")
    with TestClient(create_app(settings), base_url="http://127.0.0.1") as c:
        yield c


@pytest.fixture(scope="module")
def tiny_client(tiny_analysis_dir: Path) -> Iterator[TestClient]:
    settings = Settings(analysis=tiny_analysis_dir, compute="inline")
    with TestClient(create_app(settings), base_url="http://127.0.0.1") as c:
        yield c


def _chosen_values(folder: Path, drive: str) -> dict[tuple[int, str], dict[str, float]]:
    veh = pq.read_table(folder / "vehicles.parquet").to_pandas()
    veh = veh[(veh.drive == drive) & veh.vehicle.notna()]
    out: dict[tuple[int, str], dict[str, float]] = {}
    for r in veh.itertuples():
        out.setdefault((int(r.step), r.vehicle), {})[r.action] = r.value
    return out


def test_scene_names_each_vehicle_and_its_values(
    tiny_client: TestClient, tiny_analysis_dir: Path
) -> None:
    steps = pq.read_table(tiny_analysis_dir / "steps.parquet").to_pandas()
    drive = steps.drive.iloc[0]
    body = tiny_client.get(f"/drives/{drive}/scene").json()
    assert body["values"] is True and body["note"] is None
    want = _chosen_values(tiny_analysis_dir, drive)
    d = steps[steps.drive == drive]
    chosen = dict(zip(d.step, d.action, strict=True))
    scale = 0.0
    for k, boxes in enumerate(body["steps"]):
        ids = [b["vehicle"] for b in boxes]
        assert len(set(ids)) == len(ids) and "car_0" in ids
        for b in boxes:
            values = want.get((k, b["vehicle"]))
            assert b["values"] == values  # exactly the table's numbers
            if values is None:
                assert b["value"] is None and b["row"] is None
            else:
                assert b["value"] == values[chosen[k]] and b["row"] in ("ego", "leader")
                scale = max(scale, abs(b["value"]))
    assert body["scale"] == scale > 0
    schema = tiny_client.get("/openapi.json").json()["components"]["schemas"]
    assert {"vehicle", "row", "values", "value"} <= set(schema["SceneVehicle"]["properties"])


def test_a_scene_page_carries_its_own_steps_values(tiny_client: TestClient) -> None:
    """A page from ``cursor`` k holds step k's boxes with step k's values (not step 0's, nor
    an index past the page), the whole drive's scale, and the next cursor."""
    drive = max(tiny_client.get("/drives?limit=50").json(), key=lambda d: d["steps"])
    whole = tiny_client.get(f"/drives/{drive['id']}/scene").json()
    n = len(whole["steps"])
    assert n >= 3
    for k in range(1, n):
        page = tiny_client.get(f"/drives/{drive['id']}/scene?cursor={k}&limit=1").json()
        assert page["first_step"] == k and page["steps"] == [whole["steps"][k]]
        assert page["scale"] == whole["scale"]
        assert page["next_cursor"] == (k + 1 if k + 1 < n else None)


def test_old_recording_scene_has_no_values(v1_analysis_dir: Path) -> None:
    with TestClient(
        create_app(Settings(analysis=v1_analysis_dir, compute="inline")),
        base_url="http://127.0.0.1",
    ) as c:
        drive = c.get("/drives").json()[0]["id"]
        body = c.get(f"/drives/{drive}/scene").json()
    assert body["values"] is False and "schema version 4" in body["note"]
    assert body["steps"][0] and all(b["value"] is None for b in body["steps"][0])


def _rgb(css: str) -> tuple[int, ...]:
    return tuple(int(v) for v in css.removeprefix("rgb(").removesuffix(")").split(","))


def test_page_colours_cars_by_their_values(vehicles_analysis_dir: Path, browser) -> None:  # noqa: F811
    url, srv, t = _serve(vehicles_analysis_dir)
    try:
        page = browser.new_page()
        errors: list[str] = []
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(f"{url}/")
        page.wait_for_selector("body[data-ready='1']", timeout=30_000)
        drive = page.eval_on_selector("#drive", "s => s.value")
        want = _chosen_values(vehicles_analysis_dir, drive)
        steps = pq.read_table(vehicles_analysis_dir / "steps.parquet").to_pandas()
        d = steps[steps.drive == drive]
        chosen = dict(zip(d.step, d.action, strict=True))
        scale = max(abs(v[chosen[s]]) for (s, _), v in want.items())
        checked = 0
        for k in (0, len(d) // 2, len(d) - 1):
            page.eval_on_selector(
                "#step", f"(s) => {{ s.value = {k}; s.dispatchEvent(new Event('input')); }}"
            )
            page.wait_for_function(f"document.getElementById('step').value == '{k}'")
            page.wait_for_timeout(300)
            cars = page.eval_on_selector_all(
                "#scene g.car",
                "gs => gs.map(g => ({id: g.dataset.vehicle, value: g.dataset.value ?? null, "
                "fill: g.querySelector('rect').getAttribute('fill'), "
                "title: g.querySelector('title').textContent}))",
            )
            valued = []
            for c in cars:
                v = want.get((k, c["id"]))
                if v is None:
                    assert c["value"] is None and c["fill"] == "rgb(150,150,150)"
                    continue
                value = v[chosen[k]]
                assert float(c["value"]) == value
                rgb = _rgb(c["fill"])
                assert rgb == diverging([value], scale)[0]  # the timeline's colours, exactly
                assert (rgb[0] > rgb[2]) == (value > 0) or value == 0  # red up, blue down
                assert f"{value:+.3f}" in c["title"]  # the value on hover
                valued.append((value, rgb[0] - rgb[2]))
                checked += 1
            by_value = sorted(valued)
            assert [r for _, r in by_value] == sorted(r for _, r in by_value)  # order kept
            assert page.locator("#scene-legend rect").count() == 5
        assert checked >= 6 and errors == []
    finally:
        srv.should_exit = True
        t.join(10)


def test_summary_says_which_car_mattered(
    client: TestClient,
    vehicles_analysis_dir: Path,
    v1_analysis_dir: Path,
    browser,  # noqa: F811
) -> None:
    """``GET /summary``'s ``vehicles`` and the Analysis view's table, against a recount
    from vehicles.parquet (car-following: the leader is the only other car observed)."""
    veh = pq.read_table(vehicles_analysis_dir / "vehicles.parquet").to_pandas()
    seen = veh[(veh.row == "leader") & veh.vehicle.notna()]
    body = client.get("/summary").json()["vehicles"]
    assert body["rows"] == ["leader", "ego"] and body["classes"][0] == "leader"
    for action, g in seen.groupby("action"):
        top = body["most_influential"][action]
        assert top["steps"] == top["counts"]["leader"] == g.step.size
        assert top["shares"]["leader"] == 1.0
    with TestClient(
        create_app(Settings(analysis=v1_analysis_dir, compute="inline")),
        base_url="http://127.0.0.1",
    ) as c:
        assert c.get("/summary").json()["vehicles"] is None  # an older recording
    url, srv, thread = _serve(vehicles_analysis_dir)
    try:
        page = browser.new_page()
        page.goto(f"{url}/#summary")
        page.wait_for_selector("body[data-summary-ready='1']", timeout=30_000)
        assert page.is_visible("#sum-vehicles")
        rows = page.eval_on_selector_all(
            "#influence tbody tr",
            "rs => Object.fromEntries(rs.map(r => [r.dataset.action, Object.fromEntries("
            "[...r.querySelectorAll('td[data-field]')].map(td => [td.dataset.field, "
            "Number(td.dataset.value)]))]))",
        )
        assert set(rows) == set(body["most_influential"])
        for action, shown in rows.items():
            top = body["most_influential"][action]
            assert shown == {"steps": top["steps"], **top["shares"]}
    finally:
        srv.should_exit = True
        thread.join(10)
