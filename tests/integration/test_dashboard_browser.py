"""`pbrl dashboard` in a real headless Chromium (Debian's `chromium` and `chromium-driver`, driven by
Selenium through the system chromedriver; skipped when they are not installed).

Two dashboards, each a real `pbrl dashboard` process: one over the database of a real coordinator
and worker running a tiny job, whose progress must advance on the page without a reload and whose
plotted curve must equal the metrics rows; one over a copy of the committed experiment database
(docs/results/reproduce-push/pbrl.db), whose experiment page must draw the report's numbers. Every
page must load with no console error; a screenshot of each is saved under $PBRL_TEST_ARTIFACTS
(default: the test's tmp directory) and its path printed.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import signal
import sqlite3
import time
import urllib.request
from pathlib import Path

import pytest

from harness import BIN, service
from helpers import free_address, free_port, query, wait_for

CHROMIUM = shutil.which("chromium")
CHROMEDRIVER = shutil.which("chromedriver")
pytestmark = pytest.mark.skipif(not (CHROMIUM and CHROMEDRIVER),
                                reason="needs Debian's chromium and chromium-driver "
                                       "(apt-get install chromium chromium-driver)")
COMMITTED_DB = Path(__file__).resolve().parents[2] / "docs" / "results" / "reproduce-push" / "pbrl.db"
# A self-play job of 500 iterations of 200 env steps: it is watched while it runs, never to its end.
JOB_TIMESTEPS = 100_000
PAGE_WAIT_S = 20


@pytest.fixture(scope="module")
def browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    options = Options()
    options.binary_location = CHROMIUM
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                 "--window-size=1280,900", "--no-first-run", "--disable-extensions"):
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    driver.set_page_load_timeout(30)
    yield driver
    driver.quit()


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory) -> Path:
    where = Path(os.environ.get("PBRL_TEST_ARTIFACTS") or tmp_path_factory.mktemp("artifacts")) / "dashboard"
    where.mkdir(parents=True, exist_ok=True)
    return where


def start_dashboard(svc, name: str, db: Path) -> str:
    port = free_port()
    svc.start(name, [str(BIN / "pbrl"), "dashboard", "--db", str(db), "--bind", f"127.0.0.1:{port}"])
    url = f"http://127.0.0.1:{port}"

    def answering():
        try:
            with urllib.request.urlopen(f"{url}/api/jobs", timeout=2) as reply:
                return reply.status == 200
        except OSError:
            assert svc.procs[name].poll() is None, svc.log(name)
            return False

    wait_for(answering, 60, f"the dashboard {name}")
    return url


@contextlib.contextmanager
def browsed_service(tmp_path: Path, driver):
    """`harness.service`, with the browser's log emptied first and its page left before the
    processes stop (a page still polling a stopped dashboard logs connection errors)."""
    driver.get_log("browser")
    with service(tmp_path) as svc:
        try:
            yield svc
        finally:
            driver.get("about:blank")


def console_errors(driver) -> list[dict]:
    return [entry for entry in driver.get_log("browser") if entry["level"] == "SEVERE"]


def open_page(driver, url: str, ready_js: str) -> None:
    """Load `url` and wait until `ready_js` is true (the page has drawn its JSON)."""
    driver.get(url)
    wait_for(lambda: driver.execute_script(f"return Boolean({ready_js})"), PAGE_WAIT_S, f"{url} to draw")


def screenshot(driver, capsys, path: Path) -> None:
    """The whole page, at its full height (measured again once the charts have followed the resize)."""
    for _ in range(2):
        height = driver.execute_script("return document.documentElement.scrollHeight")
        driver.set_window_size(1280, min(max(height, 600), 6000))
        time.sleep(0.5)
    driver.save_screenshot(str(path))
    driver.set_window_size(1280, 900)
    with capsys.disabled():
        print(f"\ndashboard screenshot: {path}")


def shown_done(driver) -> int:
    """The timesteps done that the job page's progress shows."""
    return int(driver.execute_script(
        "const p = document.querySelector('#facts .progress'); return p ? Number(p.dataset.done) : -1"))


def plotted_curves(driver) -> dict[str, list[tuple[int, float]]]:
    """The learning curves as the chart holds them: policy id -> (x, y) points."""
    traces = driver.execute_script(
        "return document.getElementById('curves').data.map(t => [t.meta, Array.from(t.x), Array.from(t.y)])")
    return {policy_id: list(zip(xs, ys)) for policy_id, xs, ys in traces}


def test_a_running_jobs_page_follows_it_and_plots_its_rows(tmp_path, browser, artifacts, capsys):
    with browsed_service(tmp_path, browser) as svc:
        host = free_address()
        svc.coordinator(host)
        svc.worker("w1", host)
        job_id = svc.submit(host, "selfplay", "--env", "simple_push_comm10", "--timesteps", str(JOB_TIMESTEPS),
                            "--name", "live")
        url = start_dashboard(svc, "dashboard", tmp_path / "pbrl.db")

        open_page(browser, f"{url}/jobs/{job_id}", "document.querySelector('#facts')")
        browser.execute_script("window.pbrlSamePage = true")
        first = wait_for(lambda: shown_done(browser) if shown_done(browser) > 0 else None, 120,
                         "the job page to show the job under way")
        # A few iterations more: the curves then have points enough to compare.
        later = wait_for(lambda: shown_done(browser) if shown_done(browser) > max(first, 800) else None, 60,
                         f"the page's progress to pass {max(first, 800)}")
        assert browser.execute_script("return window.pbrlSamePage === true"), "the page was reloaded"
        assert first < later < JOB_TIMESTEPS

        # Freeze the worker (with its task process) so that the rows stop changing, then the page
        # must come to plot exactly the rows there are.
        svc.signal("w1", signal.SIGSTOP)

        def rows() -> dict[str, list[tuple[int, float]]]:
            with sqlite3.connect(tmp_path / "pbrl.db") as con:
                policies = [p for (p,) in con.execute("SELECT id FROM policies WHERE job_id = ? ORDER BY id", (job_id,))]
                return {policy_id: con.execute(
                    "SELECT timesteps, episode_return_mean FROM metrics WHERE policy_id = ? AND "
                    "episode_return_mean IS NOT NULL ORDER BY timesteps", (policy_id,)).fetchall()
                    for policy_id in policies}

        plotted = wait_for(lambda: plotted_curves(browser) if plotted_curves(browser) == rows() else None,
                           PAGE_WAIT_S, "the plotted curves to equal the metrics rows")
        assert len(plotted) == 2 and all(len(points) >= 2 for points in plotted.values())
        assert shown_done(browser) == query(tmp_path / "pbrl.db", "SELECT timesteps_done FROM jobs WHERE id = ?",
                                            job_id)[0][0]
        assert browser.execute_script("return window.pbrlSamePage === true")
        screenshot(browser, capsys, artifacts / "live-job.png")
        assert console_errors(browser) == []

        open_page(browser, f"{url}/", f"document.querySelector('tr[data-job=\"{job_id}\"] .progress')")
        assert "live" in browser.find_element("css selector", f'tr[data-job="{job_id}"]').text
        screenshot(browser, capsys, artifacts / "live-jobs.png")
        open_page(browser, f"{url}/workers", "document.querySelector('tr[data-worker]')")
        assert "alive" in browser.find_element("css selector", "tr[data-worker]").text
        screenshot(browser, capsys, artifacts / "live-workers.png")
        assert console_errors(browser) == []


def test_the_committed_experiment_in_every_page(tmp_path, browser, artifacts, capsys):
    db = tmp_path / "reproduce-push.db"
    shutil.copyfile(COMMITTED_DB, db)  # the committed file stays as it is
    written = hashlib.sha256(db.read_bytes()).hexdigest()
    with browsed_service(tmp_path, browser) as svc:
        url = start_dashboard(svc, "dashboard", db)
        experiment_id = 1
        (attack_id, adversary), *_ = query(db, "SELECT attack_job_id, adversary_policy_id FROM exploitability_results "
                                               "ORDER BY attack_job_id")

        open_page(browser, f"{url}/", "document.querySelectorAll('tr[data-job]').length > 0")
        (jobs,) = query(db, "SELECT COUNT(*) FROM jobs")[0]
        assert len(browser.find_elements("css selector", "tr[data-job]")) == jobs
        screenshot(browser, capsys, artifacts / "jobs.png")

        open_page(browser, f"{url}/experiments/{experiment_id}",
                  "document.getElementById('bars-1')?.data")
        attacks = browser.find_elements("css selector", "#exploitability table")[1].find_elements(
            "css selector", "tbody tr")
        assert len(attacks) == len(query(db, "SELECT * FROM exploitability WHERE experiment_id = ?", experiment_id))
        # The adversary curves drawn are the report's: its mean band of each victim group.
        from pbrl import report

        engine = report.open_database(str(db))
        groups = report.summarize(report.load_report(engine, str(experiment_id)))
        engine.dispose()
        for i, summary in enumerate(groups):
            means = browser.execute_script(
                f"return document.getElementById('adversary-curves-{i}').data.find(t => t.meta === 'mean').y")
            assert means == pytest.approx(summary.adversary_band.mean.tolist())
        screenshot(browser, capsys, artifacts / "experiment.png")

        open_page(browser, f"{url}/jobs/{attack_id}", "document.getElementById('curves')?.data")
        rows = query(db, "SELECT timesteps, episode_return_mean FROM metrics WHERE policy_id = ? AND "
                         "episode_return_mean IS NOT NULL ORDER BY timesteps", adversary)
        assert plotted_curves(browser) == {adversary: rows}
        screenshot(browser, capsys, artifacts / "attack-job.png")

        open_page(browser, f"{url}/workers", "document.querySelector('tr[data-worker]')")
        screenshot(browser, capsys, artifacts / "workers.png")
        assert console_errors(browser) == []
    assert hashlib.sha256(db.read_bytes()).hexdigest() == written, "the dashboard changed the database"
