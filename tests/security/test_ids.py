"""Ids that become paths (issue 35, defect 7): ``validate_id`` matched with ``$``, which
lets a final newline through; every door an id comes in by refuses it now."""

from __future__ import annotations

from pathlib import Path

import pytest

from infra.ids import validate_id
from tests.security import harness
from tests.security.craft import PAPER_MODEL


@pytest.mark.parametrize("bad", ["x\n", "x\r", "..", ".x", "a/b", "", "a" * 129, "x\n\n"])
def test_validate_id_refuses(bad: str) -> None:
    with pytest.raises(ValueError, match="not a valid id"):
        validate_id(bad)


@pytest.mark.parametrize("good", ["x", "4e58ccbf-0-0001", "a.b_c-d", "a" * 128])
def test_validate_id_accepts(good: str) -> None:
    assert validate_id(good) == good


def test_record_refuses_a_name_ending_in_a_newline(tmp_path: Path) -> None:
    out = tmp_path / "out"
    r = harness.run(
        "record", "--model", PAPER_MODEL, "--out", out, "--drives", "1", "--name", "s\n"
    )
    harness.assert_refused(r, "--name 's\\\\n' is not a valid id")
    harness.assert_nothing_written(out)


def test_the_service_refuses_a_drive_id_ending_in_a_newline(tiny_analysis_dir: Path) -> None:
    from fastapi.testclient import TestClient

    from service.main import create_app
    from service.settings import Settings

    app = create_app(Settings(analysis=tiny_analysis_dir, compute="inline"))
    with TestClient(app, base_url="http://127.0.0.1") as c:
        drive = c.get("/drives").json()[0]["id"]
        assert c.get(f"/drives/{drive}").status_code == 200
        assert c.get(f"/drives/{drive}%0A").status_code in (404, 422)
        r = c.post("/explain", json={"drive": f"{drive}\n", "step": 0})
        assert r.status_code == 422, r.text
