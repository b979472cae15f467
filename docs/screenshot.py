"""The what-if page's screenshot for the README (``make docs``): serves an analysis on a
free loopback port and photographs the page in Debian's chromium via playwright.

Usage: python docs/screenshot.py ANALYSIS OUT.png
"""

from __future__ import annotations

import shutil
import socket
import sys
import threading
import time
from pathlib import Path


def main(analysis: Path, out: Path) -> None:
    import httpx
    import uvicorn
    from playwright.sync_api import sync_playwright

    from service.main import create_app
    from service.settings import Settings

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    app = create_app(Settings(analysis=analysis, compute="inline"))
    srv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    threading.Thread(target=srv.run, daemon=True).start()
    url = f"http://127.0.0.1:{port}"
    for _ in range(200):
        try:
            if httpx.get(f"{url}/healthz").status_code == 200:
                break
        except httpx.HTTPError:
            time.sleep(0.05)
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        raise SystemExit("chromium is not installed: `make install` installs it")
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        page.goto(f"{url}/")
        page.wait_for_selector("body[data-ready='1']", timeout=30_000)
        page.eval_on_selector(
            "#step", "e => { e.value = 12; e.dispatchEvent(new Event('input')); }"
        )
        page.wait_for_timeout(1500)
        page.screenshot(path=str(out), full_page=True)
        browser.close()
    srv.should_exit = True
    print(f"wrote {out}")


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
