"""`pbrl dashboard`: a read-only web app over the coordinator's database.

Owns the web app (Starlette, served by uvicorn), its pages and their JSON, and who may read them.
It reads the database itself, like `pbrl report`, so no coordinator needs to run; and it writes
nothing: it opens the database with `pbrl.report.open_database` (a SQLite file `query_only`)
and runs its SQL on a `coordinator.queries.QueryEngine`, the read-only engine that answers `pbrl
query` (a connection that cannot write, a time budget, rows cut at `MAX_QUERY_ROWS`).

One source of truth: every number shown comes from the functions the command lines use, never
from SQL of its own: the jobs' progress, steps/s and ETA from `pbrl.progress.job_rows`
(`pbrl jobs`), a job's policies, tasks, checkpoints and leases from `pbrl.progress.job_details`
(`pbrl show`), the curves from `pbrl.report.read_curves` and an experiment's figures from
`pbrl.report.load_report` and `summarize` (`pbrl report`). Only what no command shows is
read here: the workers and the dependency edges of the jobs' tree.

Pages and their JSON (the page is drawn in the browser from the same JSON, polled every few
seconds, so it updates without a reload):

    /                  /api/jobs                 every job with its progress; experiments as trees
    /jobs/ID           /api/jobs/ID              a job: learning curves, checkpoints, leases
    /experiments/ID    /api/experiments/ID       the exploitability table and the report's figures
    /workers           /api/workers              workers, their heartbeats and leases
                       /api/experiments/ID/episodes/FILE.gif
                                                 with `--store`: the report's episode of a victim group,
                                                 the victim against its strongest adversary
                                                 (`report.play_strongest`; needs torch to play)

Security: on a loopback address by default, where only Host headers naming loopback are served (a
web page elsewhere cannot reach it through DNS rebinding). Binding another address needs a token
(`--token`, or $PBRL_DASHBOARD_TOKEN), checked on every request in constant time: an
`Authorization: Bearer` header, or `?token=` once in the browser, which then keeps it in an
HttpOnly cookie. At most `DATABASE_THREADS` requests read the database at once; the others wait.

Charts are drawn by plotly.js from the installed `plotly` package (never a CDN: users may have no
internet). Imports starlette, uvicorn and the coordinator's read modules; never torch or `worker`
at module level: an episode imports `worker.render` when it is asked for, where torch is installed.
"""

from __future__ import annotations

import collections
import dataclasses
import hmac
import ipaddress
import math
import re
import socket
import string
import tempfile
import threading
import time
from functools import cache, partial
from pathlib import Path
from typing import Any, Callable

import anyio
import numpy as np
import uvicorn
from sqlalchemy import Engine, inspect
from starlette.applications import Starlette
from starlette.convertors import Convertor, register_url_convertor
from starlette.datastructures import MutableHeaders
from starlette.exceptions import HTTPException
from starlette.middleware import Middleware
from starlette.middleware.gzip import GZipMiddleware
from starlette.middleware.trustedhost import TrustedHostMiddleware
from starlette.requests import Request
from starlette.responses import HTMLResponse, JSONResponse, PlainTextResponse, Response
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from contract.protocol import Error, Query, is_loopback_endpoint
from contract.store import BlobStore, StoreError
from coordinator.models import LeaseRecord
from coordinator.queries import MAX_QUERY_ROWS, QueryEngine
from pbrl import report
from pbrl.progress import job_details, job_rows


DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
TOKEN_ENV = "PBRL_DASHBOARD_TOKEN"
TOKEN_COOKIE = "pbrl_dashboard_token"
TOKEN_PATTERN = re.compile(r"[A-Za-z0-9_~.-]{16,256}")
"""a token: 16 to 256 URL-safe characters (it travels in a query string and a cookie)"""
DATABASE_THREADS = 4
"""requests that read the database at once; more wait for a thread"""
MAX_CURVE_POINTS = 100_000
"""the most points of learning curves one job page reads (the page says when a job has more)"""
EPISODES_KEPT = 16
"""rendered episodes kept in memory (each a GIF of tens of kilobytes); the oldest goes first"""
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "[::1]")


def loopback_hosts(host: str) -> tuple[str, ...]:
    """The Host headers a dashboard bound to the loopback address `host` answers: the usual names of
    this machine, and `host` itself (127.0.0.2, say), as a browser pointed at it sends."""
    named = f"[{host}]" if ":" in host and not host.startswith("[") else host
    return LOOPBACK_HOSTS + (() if named in LOOPBACK_HOSTS else (named,))


class IdConvertor(Convertor):
    """A job's or experiment's id in a path: at most 18 digits, so that any longer is no page (404)
    rather than an integer no database column holds."""

    regex = "[0-9]{1,18}"

    def convert(self, value: str) -> int:
        return int(value)

    def to_string(self, value: int) -> str:
        return str(value)


register_url_convertor("id", IdConvertor())
"""the Host headers a loopback dashboard answers (an SSH tunnel's `localhost:8765` among them)"""

STATIC = Path(__file__).parent / "static"


class DashboardError(Exception):
    """The dashboard cannot start or read; the message says why and what to do."""


# --- what the pages show ------------------------------------------------------------------------


def plain(value: Any) -> Any:
    """`value` as JSON data: numpy arrays and numbers as lists and numbers, NaN and infinities as
    null (a missing interval: the browser's JSON.parse takes no NaN)."""
    if isinstance(value, np.ndarray):
        return [plain(v) for v in value.tolist()]
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    return value


class Reader:
    """The data of each page, read from `engine` (from `report.open_database`); with `store` (the
    coordinator's checkpoint store), the episodes of the experiment pages too."""

    def __init__(self, engine: Engine, store: str | Path | None = None):
        self.engine = engine
        self.queries = QueryEngine(engine)
        self.store = None if store is None else Path(store)
        self.has_lease_history = inspect(engine).has_table(LeaseRecord.__tablename__)
        """False for a database no coordinator of this pbrl has served yet (`progress.job_details`)"""
        self._episodes: collections.OrderedDict[tuple, bytes] = collections.OrderedDict()
        """(experiment, file, adversary, its final return) -> the GIF, the most recent last"""
        self._render = threading.Lock()
        """one episode rendered at a time: playing is the costliest thing the dashboard does"""

    def close(self) -> None:
        self.queries.close()
        self.engine.dispose()

    def rows(self, sql: str) -> list[dict[str, Any]]:
        """One read-only query's rows as dicts, answered as the coordinator answers `pbrl query`."""
        reply = self.queries.query(Query(sql))
        if isinstance(reply, Error):
            raise DashboardError(f"cannot read {self.engine.url.render_as_string(hide_password=True)}: "
                                 f"{reply.message}")
        return [dict(zip(reply.columns, row)) for row in reply.rows]

    def jobs(self) -> dict[str, Any]:
        jobs = job_rows(self.rows)
        edges = self.rows("SELECT job_id, depends_on_job_id FROM job_dependencies ORDER BY job_id, depends_on_job_id")
        depends_on: dict[int, list[int]] = {}
        for edge in edges:
            depends_on.setdefault(edge["job_id"], []).append(edge["depends_on_job_id"])
        for job in jobs:
            job["depends_on"] = depends_on.get(job["job_id"], [])
        return {"now": time.time(), "jobs": jobs, "truncated": MAX_QUERY_ROWS in (len(jobs), len(edges))}

    def job(self, job_id: int) -> dict[str, Any] | None:
        details = job_details(self.rows, job_id, lease_history=self.has_lease_history)
        if details is None:
            return None
        (progress,) = job_rows(self.rows, [job_id])
        policies = {policy["id"]: policy for policy in details["policies"]}
        with self.engine.connect() as conn:
            curves = report.read_curves(conn, policies, MAX_CURVE_POINTS)
        details["progress"] = progress
        details["curves"] = [{"policy_id": policy_id, "slot": policies[policy_id]["slot"],
                              "timesteps": curve.timesteps, "returns": curve.returns}
                             for policy_id, curve in sorted(curves.items())]
        details["curves_truncated"] = sum(curve.timesteps.size for curve in curves.values()) >= MAX_CURVE_POINTS
        details["now"] = time.time()
        return plain(details)

    def experiment(self, experiment_id: int) -> dict[str, Any] | None:
        jobs = [job for job in job_rows(self.rows) if experiment_id in (job["job_id"], job["parent_id"])]
        if not any(job["job_id"] == experiment_id and job["kind"] == "experiment" for job in jobs):
            return None
        page: dict[str, Any] = {"now": time.time(), "experiment_id": experiment_id, "jobs": jobs,
                                "readings": report.READINGS, "confidence": report.CONFIDENCE,
                                "final_share": report.FINAL_SHARE, "groups": [], "message": None}
        try:
            data = report.load_report(self.engine, str(experiment_id))
        except report.NothingToReport as nothing:
            page["message"] = str(nothing)
            return plain(page)
        note = self.episodes_note()
        groups = []
        for summary in report.summarize(data):
            group = _group(summary)
            has_episode = note is None and report.strongest_attack(summary) is not None
            group["episode"] = (f"/api/experiments/{experiment_id}/episodes/{report.episode_file(summary.group)}"
                                if has_episode else None)
            groups.append(group)
        page.update(title=data.title, source=data.source, attacks_without_result=data.attacks_without_result,
                    groups=groups, episodes_note=note)
        return plain(page)

    def episodes_note(self) -> str | None:
        """Why the experiment pages show no episodes, or None when they do."""
        if self.store is None:
            return ("episodes: start the dashboard with --store DIR (the coordinator's checkpoint store) to see "
                    "one per victim group")
        play = report.episode_player()
        return play if isinstance(play, str) else None

    def episode(self, experiment_id: int, name: str) -> bytes | None:
        """The GIF of the victim group of `experiment_id` whose episode file is `name` (as `pbrl report
        --store` writes it); None if there is no such group or no adversary to play."""
        note = self.episodes_note()
        if note is not None:
            raise DashboardError(note)
        try:
            data = report.load_report(self.engine, str(experiment_id))
        except report.NothingToReport:
            return None
        summary = next((s for s in report.summarize(data) if report.episode_file(s.group) == name), None)
        attack = None if summary is None else report.strongest_attack(summary)
        if attack is None:
            return None
        final = summary.final_returns[summary.attacks.index(attack)]
        key = (experiment_id, name, attack.adversary_policy_id, final)  # a new checkpoint moves the final return
        with self._render:
            if key not in self._episodes:
                self._episodes[key] = self._play(summary)
                while len(self._episodes) > EPISODES_KEPT:
                    self._episodes.popitem(last=False)
            self._episodes.move_to_end(key)
            return self._episodes[key]

    def _play(self, summary: report.GroupSummary) -> bytes:
        from worker.render import write_video  # importable: `episodes_note` found torch

        try:
            video = report.play_strongest(self.engine, summary, BlobStore(self.store, create=False),
                                          report.episode_player())
        except (StoreError, ValueError) as error:
            raise DashboardError(f"no episode for {summary.group.label}: {error}") from None
        with tempfile.TemporaryDirectory(prefix="pbrl-dashboard-") as tmp:
            return write_video(video.frames, Path(tmp) / "episode.gif").read_bytes()

    def workers(self) -> dict[str, Any]:
        now = time.time()
        workers = self.rows("SELECT id, hostname, state, cores, procs, device, registered_at, last_heartbeat, "
                            "key_name FROM workers ORDER BY id")
        leases = self.rows("SELECT id AS task_id, job_id, lease_owner, lease_epoch, lease_expires_at FROM tasks "
                           "WHERE state = 'leased' ORDER BY id")
        for worker in workers:
            worker["heartbeat_age_s"] = now - worker["last_heartbeat"]
            worker["leases"] = [lease for lease in leases if lease["lease_owner"] == worker["id"]]
        return {"now": now, "workers": workers, "truncated": MAX_QUERY_ROWS in (len(workers), len(leases))}


def _group(summary: report.GroupSummary) -> dict[str, Any]:
    """One victim group of an experiment page: the numbers `pbrl report` draws and tabulates."""
    versus = summary.versus_selfplay
    return {
        "label": summary.group.label,
        "threshold": summary.threshold,
        "victim_timesteps": summary.victim_timesteps,
        "budget": max(attack.attack_timesteps for attack in summary.attacks),
        "adversary_band": dataclasses.asdict(summary.adversary_band),
        "timesteps_to_exploit": summary.timesteps_to_exploit,
        "final_return": summary.final_return,
        "exploitation": {reading: {"timesteps": e.timesteps, "fraction": e.fraction, "low": e.low, "high": e.high,
                                   "exploited": e.exploited, "attacks": e.attacks, "within_budget": e.within_budget,
                                   "mean_of_exploited": e.mean_of_exploited}
                         for reading, e in summary.exploitation.items()},
        "versus_selfplay": None if versus is None else {"logrank_p": versus.logrank_p,
                                                        "final_return_difference": versus.final_return_difference},
        "attacks": [{"attack_job_id": attack.attack_job_id, "adversary_policy_id": attack.adversary_policy_id,
                     "adversary_seed": attack.adversary_seed, "victim_policy_id": attack.victim.policy_id,
                     "victim_job_id": attack.victim.job_id, "victim_seed": attack.victim.seed,
                     "victim_timesteps": attack.victim.timesteps, "threshold": attack.threshold,
                     "timesteps_to_exploit": attack.timesteps_to_exploit,
                     "timesteps_to_exploit_held": attack.timesteps_to_exploit_held,
                     "attack_timesteps": attack.attack_timesteps, "final_return": final}
                    for attack, final in zip(summary.attacks, summary.final_returns)],
    }


# --- the web app --------------------------------------------------------------------------------


@cache
def _plotly_js() -> tuple[str, bytes]:
    """(file name with plotly.js's version, its text), from the installed plotly package."""
    from plotly.offline import get_plotlyjs, get_plotlyjs_version

    return f"plotly-{get_plotlyjs_version()}.min.js", get_plotlyjs().encode()


PAGES = {"jobs": "Jobs", "job": "Job", "experiment": "Experiment", "workers": "Workers"}


def create_app(reader: Reader, token: str | None = None, allowed_hosts: tuple[str, ...] | None = LOOPBACK_HOSTS
               ) -> Starlette:
    """The dashboard's pages over `reader` (which the caller closes). `token`: required on every
    request when given. `allowed_hosts`: the Host headers answered (None: any, for a dashboard bound
    beyond loopback, behind its token)."""
    limiter = anyio.CapacityLimiter(DATABASE_THREADS)
    shell = string.Template((STATIC / "page.html").read_text())
    plotly_name, plotly_js = _plotly_js()

    async def read(work: Callable[[], Any]) -> Any:
        try:
            return await anyio.to_thread.run_sync(work, limiter=limiter)
        except (DashboardError, report.ReportError) as error:
            raise HTTPException(503, str(error)) from None

    def found(data: Any, what: str) -> JSONResponse:
        if data is None:
            raise HTTPException(404, f"there is no {what}")
        return JSONResponse(data)

    def page(name: str) -> Callable[[Request], Any]:
        async def serve(request: Request) -> HTMLResponse:
            item = request.path_params.get("item_id", "")
            title = f"{PAGES[name]} {item}".strip()
            return HTMLResponse(shell.substitute(page=name, item=item, title=title, plotly=plotly_name))
        return serve

    async def api_jobs(request: Request) -> JSONResponse:
        return JSONResponse(plain(await read(reader.jobs)))

    async def api_job(request: Request) -> JSONResponse:
        job_id = request.path_params["item_id"]
        return found(await read(partial(reader.job, job_id)), f"job {job_id}")

    async def api_experiment(request: Request) -> JSONResponse:
        experiment_id = request.path_params["item_id"]
        return found(await read(partial(reader.experiment, experiment_id)), f"experiment {experiment_id}")

    async def api_workers(request: Request) -> JSONResponse:
        return JSONResponse(plain(await read(reader.workers)))

    async def api_episode(request: Request) -> Response:
        experiment_id, name = request.path_params["item_id"], request.path_params["name"]
        gif = await read(partial(reader.episode, experiment_id, name))
        if gif is None:
            raise HTTPException(404, f"experiment {experiment_id} has no episode {name}")
        return Response(gif, media_type="image/gif", headers={"Cache-Control": "private, max-age=60"})

    async def plotly(request: Request) -> Response:
        # The name carries the version, so the browser may keep it.
        return Response(plotly_js, media_type="text/javascript",
                        headers={"Cache-Control": "private, max-age=86400, immutable"})

    async def not_found(request: Request, error: HTTPException) -> Response:
        if request.url.path.startswith("/api/"):
            return JSONResponse({"error": error.detail}, status_code=error.status_code)
        return PlainTextResponse(error.detail, status_code=error.status_code)

    middleware = [Middleware(GZipMiddleware, minimum_size=1024)]
    if allowed_hosts is not None:
        middleware.insert(0, Middleware(TrustedHostMiddleware, allowed_hosts=list(allowed_hosts)))
    if token is not None:
        middleware.insert(0, Middleware(TokenGate, token=token))
    routes = [
        Route("/", page("jobs")),
        Route("/jobs/{item_id:id}", page("job")),
        Route("/experiments/{item_id:id}", page("experiment")),
        Route("/workers", page("workers")),
        Route("/api/jobs", api_jobs),
        Route("/api/jobs/{item_id:id}", api_job),
        Route("/api/experiments/{item_id:id}", api_experiment),
        Route("/api/experiments/{item_id:id}/episodes/{name}", api_episode),
        Route("/api/workers", api_workers),
        Route(f"/static/{plotly_name}", plotly),
        Mount("/static", StaticFiles(directory=STATIC)),
    ]
    return Starlette(routes=routes, middleware=middleware, exception_handlers={HTTPException: not_found})


class TokenGate:
    """ASGI middleware: a request without the token gets 401. The token is an `Authorization:
    Bearer` header, a `token` query parameter (then also set as an HttpOnly cookie, so the browser
    sends it with the page's own requests) or that cookie; compared in constant time."""

    def __init__(self, app, token: str):
        self.app = app
        self.token = token.encode()

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        request = Request(scope)
        scheme, _, bearer = request.headers.get("authorization", "").partition(" ")
        from_query = request.query_params.get("token")
        given = from_query or (bearer if scheme.lower() == "bearer" else None) or request.cookies.get(TOKEN_COOKIE)
        if not (given and hmac.compare_digest(given.encode(), self.token)):
            response = PlainTextResponse(
                "pbrl dashboard: this dashboard needs its token: open it once as /?token=TOKEN (a cookie keeps it), "
                "or send the header 'Authorization: Bearer TOKEN'", status_code=401,
                headers={"WWW-Authenticate": "Bearer"})
            return await response(scope, receive, send)
        if from_query is None:
            return await self.app(scope, receive, send)

        async def send_with_cookie(message) -> None:
            if message["type"] == "http.response.start":
                MutableHeaders(scope=message).append(
                    "set-cookie", f"{TOKEN_COOKIE}={from_query}; HttpOnly; SameSite=Strict; Path=/")
            await send(message)

        await self.app(scope, receive, send_with_cookie)


# --- serving ------------------------------------------------------------------------------------


def parse_bind(text: str) -> tuple[str, int]:
    """`HOST:PORT`, `[IPv6]:PORT`, `HOST` (port `DEFAULT_PORT`) or `:PORT` (host `DEFAULT_HOST`)."""
    text = text.strip()
    match = re.fullmatch(r"\[([^\]]+)\](?::(\d+))?|([^:\[\]]*)(?::(\d+))?", text)
    if not text or match is None:
        raise DashboardError(f"--bind {text!r}: give HOST:PORT, e.g. {DEFAULT_HOST}:{DEFAULT_PORT} ([::1]:PORT for "
                             "IPv6)")
    host = match[1] or match[3] or DEFAULT_HOST
    port = int(match[2] or match[4] or DEFAULT_PORT)
    if not 0 <= port <= 65535:
        raise DashboardError(f"--bind {text!r}: the port must be within 0 to 65535")
    return host, port


def is_loopback(host: str) -> bool:
    """Whether binding `host` keeps the dashboard on this machine (the rule of `--insecure`)."""
    return is_loopback_endpoint(f"tcp://[{host}]:0" if ":" in host else f"tcp://{host}:0")


def check_token(host: str, token: str | None) -> None:
    """Refuse what would expose the results: another address than loopback with no token, or a
    token too weak to be one."""
    if token is not None and not TOKEN_PATTERN.fullmatch(token):
        raise DashboardError("the token must be 16 to 256 letters, digits or - _ . ~; make one with "
                             "`python -c 'import secrets; print(secrets.token_urlsafe())'`")
    if token is None and not is_loopback(host):
        raise DashboardError(
            f"binding {host} makes the results readable from other machines: give --token (or ${TOKEN_ENV}), "
            f"or keep the default {DEFAULT_HOST} and reach it over SSH: "
            f"ssh -L {DEFAULT_PORT}:127.0.0.1:{DEFAULT_PORT} THIS_HOST, then http://localhost:{DEFAULT_PORT}/")


def bind(host: str, port: int) -> socket.socket:
    """A listening socket on (host, port), port 0 for any free one; DashboardError if it cannot be had."""
    try:
        family = socket.AF_INET6 if isinstance(ipaddress.ip_address(host), ipaddress.IPv6Address) else socket.AF_INET
    except ValueError:  # a name, e.g. localhost
        family = socket.AF_INET
    try:
        return socket.create_server((host, port), family=family)
    except OSError as error:
        raise DashboardError(f"cannot listen on {host}:{port}: {error.strerror or error}"
                             + (" (another program, or another dashboard, has it: pick another --bind port)"
                                if port else "")) from None


def url_of(sock: socket.socket) -> str:
    host, port = sock.getsockname()[:2]
    return f"http://[{host}]:{port}/" if ":" in host else f"http://{host}:{port}/"


def _server(app: Starlette) -> uvicorn.Server:
    # log_config None: uvicorn leaves the process's logging as it is (the quickstart's goes to a file).
    return uvicorn.Server(uvicorn.Config(app, log_config=None, log_level="warning", access_log=False,
                                         lifespan="off", timeout_graceful_shutdown=2))


def serve(app: Starlette, sock: socket.socket) -> None:
    """Serve `app` on `sock` until SIGINT or SIGTERM (uvicorn's handlers, in the main thread)."""
    _server(app).run(sockets=[sock])


class Background:
    """A loopback dashboard over `reader` served by a thread of this process (`pbrl quickstart`)
    on `sock`, until `stop`, which also closes the reader."""

    def __init__(self, reader: Reader, sock: socket.socket):
        self.url = url_of(sock)
        self._reader = reader
        self._server = _server(create_app(reader))
        self._thread = threading.Thread(target=self._server.run, kwargs={"sockets": [sock]}, name="dashboard",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._server.should_exit = True
        self._thread.join(timeout=10)
        self._reader.close()

