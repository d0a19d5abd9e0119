"""index.html opened in headless Chromium (Debian's `chromium`): every image loads and no request
leaves the machine. Chromium is installed here with apt-get where it is missing and the tests run
as root; otherwise they are skipped with one line saying how to install it."""
import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from reports import page
from reports.figures import CaptionedFigure, Figure, Missing
from reports.tables import CaptionedTable

CHROMIUM = Path("/usr/bin/chromium")

# Marks the DOM once every image has finished: --dump-dom then shows which ones did not load.
IMAGE_CHECK = """<script>
window.addEventListener('load', function () {
  var images = Array.from(document.images);
  var broken = images.filter(function (i) { return !(i.complete && i.naturalWidth > 0); });
  var marker = document.createElement('pre');
  marker.id = 'image-check';
  marker.textContent = JSON.stringify({images: images.length,
                                       broken: broken.map(function (i) { return i.getAttribute('src'); })});
  document.body.appendChild(marker);
});
</script>"""


def _install_chromium() -> str | None:
    """None once /usr/bin/chromium exists, else why it could not be installed."""
    if shutil.which("apt-get") is None or os.geteuid() != 0:
        return "/usr/bin/chromium missing; install Debian's package as root: apt-get install -y chromium"
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    for command in (["apt-get", "update"], ["apt-get", "install", "-y", "chromium"]):
        try:
            done = subprocess.run(command, capture_output=True, text=True, env=env, timeout=1200)
        except subprocess.TimeoutExpired:
            return f"`{' '.join(command)}` did not finish in 20 minutes"
        if done.returncode:
            last = (done.stderr.strip().splitlines() or ["no output"])[-1]
            return f"`{' '.join(command)}` failed: {last}"
    return None if CHROMIUM.exists() else "apt-get installed chromium but /usr/bin/chromium is absent"


@pytest.fixture(scope="session")
def chromium() -> Path:
    if not CHROMIUM.exists():
        why = _install_chromium()
        if why:
            pytest.skip(f"headless Chromium not available: {why}")
    return CHROMIUM


def write_report(report: Path) -> Path:
    """A report folder with two figures (one in a subfolder, a space in its name), a table and a
    missing entry."""
    def figure(n: int) -> CaptionedFigure:
        made = Figure(figsize=(3, 2))
        made.subplots().plot(np.arange(n), np.arange(n) ** 2)
        return CaptionedFigure(made, f"figure {n}")
    table = CaptionedTable(pd.DataFrame({"PI": [-0.0332]}, index=["validation"]), "table")
    entries = [page.figure_entry("curves", figure(5), report, "grid_curves"),
               page.figure_entry("box", figure(6), report, "figures/grid box"),
               page.table_entry("results", table, report, "results"),
               page.figure_entry("drive", Missing("no drive sweep"), report, "drive")]
    return page.write_index(report, [page.Section("grid", entries)])


def open_in_chromium(chromium: Path, index: Path, work: Path) -> tuple[dict, list[str]]:
    """(image check result, URLs the page asked the network stack for) of `index` in a fresh profile.
    Every host name resolves to nothing, so even a request the page made would not leave."""
    harness = index.with_name("browser_check.html")
    harness.write_text(index.read_text().replace("</body>", IMAGE_CHECK + "</body>"))
    netlog = work / "netlog.json"
    command = [str(chromium), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
               "--disable-background-networking", "--disable-component-update", "--disable-sync",
               f"--user-data-dir={work / 'profile'}", "--host-resolver-rules=MAP * ~NOTFOUND",
               f"--log-net-log={netlog}", "--virtual-time-budget=10000", "--dump-dom", harness.as_uri()]
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    marker = done.stdout.split('<pre id="image-check">', 1)[1].split("</pre>", 1)[0]
    log = json.loads(netlog.read_text())
    start_job = log["constants"]["logEventTypes"]["URL_REQUEST_START_JOB"]
    # the page's own requests are keyed by its file:// site; Chromium's background services
    # (update checks) are not, and the resolver rule stops those anyway
    from_page = [e["params"]["url"] for e in log["events"] if e["type"] == start_job
                 and e.get("params", {}).get("network_isolation_key", "").startswith("file://")]
    return json.loads(marker), from_page


def test_every_image_of_the_report_loads_and_the_page_makes_no_network_request(chromium, tmp_path):
    report = tmp_path / "report"
    index = write_report(report)
    check, requests = open_in_chromium(chromium, index, tmp_path)
    assert check == {"images": 2, "broken": []}
    assert requests == []


def test_the_browser_check_catches_a_broken_image_and_an_external_request(chromium, tmp_path):
    report = tmp_path / "report"
    index = write_report(report)
    (report / "grid_curves.png").unlink()
    index.write_text(index.read_text().replace("</body>", '<img src="http://example.invalid/logo.png"></body>'))
    check, requests = open_in_chromium(chromium, index, tmp_path)
    assert check == {"images": 3, "broken": ["grid_curves.png", "http://example.invalid/logo.png"]}
    assert requests == ["http://example.invalid/logo.png"]


def test_without_chromium_or_root_the_skip_says_how_to_install_it(monkeypatch):
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    assert _install_chromium() == "/usr/bin/chromium missing; install Debian's package as root: apt-get install -y chromium"
