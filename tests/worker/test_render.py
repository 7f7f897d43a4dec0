"""`worker.render` and `pbrl render`: episodes played from checkpoints, drawn, written as videos;
`pbrl report --store` embedding one per victim group (with and without torch), and `pbrl dashboard
--store` serving the same.

The CLI and the report run as real processes on real checkpoint files, a real SQLite database
and a real blob store.
"""

import io
import json
import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from starlette.testclient import TestClient

from contract.store import BlobStore
from coordinator.db import init_db, make_engine, session_factory
from coordinator.models import Checkpoint, ExploitabilityResult, Job, JobKind, JobState, Metric, Policy, Task, TaskKind
import envs
from pbrl import dashboard, report
from policies import ActorCritic, PPOConfig, PPOLearner, save_checkpoint
from worker.render import play, write_video

BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parents[2]
CONFIG = PPOConfig(batch_size=64, minibatch_size=32, num_envs=8, hidden_sizes=(8,))


def checkpoint(env_name: str, agent: str, seed: int) -> bytes:
    env = envs.make_vec(env_name, num_envs=1)
    torch.manual_seed(seed)
    model = ActorCritic.from_spaces(env.observation_space(agent), env.action_space(agent), (8,))
    return save_checkpoint(PPOLearner(model, CONFIG, seed=0), {"env": env_name, "agent": agent, "timesteps": 0})


@pytest.fixture(scope="module")
def push():
    return checkpoint("simple_push_comm10", "adversary_0", 1), checkpoint("simple_push_comm10", "agent_0", 2)


def gif_frames(path: Path | io.BytesIO) -> list[tuple[np.ndarray, int]]:
    """Each frame of a GIF as RGB with its duration (Pillow merges identical consecutive frames)."""
    with Image.open(path) as image:
        frames = []
        for index in range(image.n_frames):
            image.seek(index)
            frames.append((np.asarray(image.convert("RGB")), image.info["duration"]))
    return frames


def expand(frames: list[tuple[np.ndarray, int]], duration: int) -> list[np.ndarray]:
    return [frame for frame, ms in frames for _ in range(ms // duration)]


def test_play_draws_every_step_but_the_last_of_each_episode(push):
    video = play("simple_push_comm10", *push, episodes=2, seed=3)
    assert (video.a_side, video.b_side) == ("adversary_0", "agent_0")
    assert [(e.steps, e.cut, len(e.frames)) for e in video.episodes] == [(25, False, 25), (25, False, 25)]
    assert len(video.frames) == 50
    # Zero-sum returns, as the env reports them.
    assert all(e.returns["a"] == pytest.approx(-e.returns["b"]) for e in video.episodes)
    # Consecutive frames differ (the agents move), and a new episode starts elsewhere.
    assert not np.array_equal(video.frames[0], video.frames[1])
    assert not np.array_equal(video.frames[24], video.frames[25])

    again = play("simple_push_comm10", *push, episodes=2, seed=3)
    assert all(np.array_equal(x, y) for x, y in zip(video.frames, again.frames))
    other = play("simple_push_comm10", *push, episodes=2, seed=4)
    assert not np.array_equal(video.frames[0], other.frames[0])

    cut = play("simple_push_comm10", *push, episodes=1, seed=3, max_steps=10)
    assert [(e.steps, e.cut, len(e.frames)) for e in cut.episodes] == [(10, True, 10)]
    assert all(np.array_equal(x, y) for x, y in zip(cut.frames, video.frames[:10]))


def test_play_refuses_bad_requests(push):
    with pytest.raises(ValueError, match="episodes must be a positive integer"):
        play("simple_push_comm10", *push, episodes=0)
    with pytest.raises(ValueError, match="max_steps must be a positive integer"):
        play("simple_push_comm10", *push, max_steps=0)
    with pytest.raises(ValueError, match="it must play 'agent_0'"):
        play("simple_push_comm10", push[0], push[0])


def test_gif_keeps_every_frame_exactly(push, tmp_path):
    frames = play("simple_push_comm10", *push, episodes=1, seed=0).frames
    path = write_video(frames, tmp_path / "push.gif", fps=20)
    written = gif_frames(path)
    assert all(ms % 50 == 0 for _, ms in written)
    decoded = expand(written, 50)
    assert len(decoded) == len(frames) == 25
    assert all(np.array_equal(x, y) for x, y in zip(decoded, frames))


def test_mp4_is_written_with_even_sides(push, tmp_path):
    import imageio.v3 as imageio  # pbrl[video], which the test extras install

    frames = play("simple_push_comm10", *push, episodes=1, seed=0, max_steps=8).frames
    assert frames[0].shape[0] % 2 == 1  # 256 + the token strip: odd
    path = write_video(frames, tmp_path / "push.mp4")
    read = imageio.imread(path)
    assert read.shape[0] == 8 and read.shape[1:] == (frames[0].shape[0] + 1, frames[0].shape[1], 3)


def test_bad_video_paths_are_explained(push, tmp_path, monkeypatch):
    frames = [np.zeros((4, 4, 3), dtype=np.uint8)]
    with pytest.raises(ValueError, match="ending in .gif or .mp4"):
        write_video(frames, tmp_path / "x.avi")
    with pytest.raises(ValueError, match="does not exist"):
        write_video(frames, tmp_path / "missing" / "x.gif")
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # as where pbrl[video] is not installed
    with pytest.raises(ValueError, match=r"pip install 'pbrl\[video\]'"):
        write_video(frames, tmp_path / "x.mp4")


def test_pbrl_render_writes_a_gif_from_checkpoint_files(tmp_path):
    a, b = tmp_path / "a.safetensors", tmp_path / "b.safetensors"
    a.write_bytes(checkpoint("laser_tag", "player_0", 1))
    b.write_bytes(checkpoint("laser_tag", "player_1", 2))
    out = tmp_path / "lt.gif"
    result = subprocess.run([BIN / "pbrl", "render", "--env", "laser_tag", "--a", str(a), "--b", str(b),
                             "--episodes", "2", "--max-steps", "30", "--seed", "5", "--out", str(out)],
                            capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines()[0] == f"{out}: 2 episodes, 60 frames of 168x176 at 10 fps"
    written = gif_frames(out)
    assert {frame.shape for frame, _ in written} == {(176, 168, 3)}
    assert len(expand(written, 100)) == 60
    # The first frame is the reset of the env seeded as `play` seeds it.
    expected = play("laser_tag", a.read_bytes(), b.read_bytes(), episodes=1, seed=5, max_steps=1).frames[0]
    assert np.array_equal(written[0][0], expected)

    refused = subprocess.run([BIN / "pbrl", "render", "--env", "simple_push", "--a", str(a), "--b", str(b),
                              "--out", str(tmp_path / "x.gif")], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert refused.returncode == 2 and "trained on 'laser_tag', not 'simple_push'" in refused.stderr
    assert not (tmp_path / "x.gif").exists()


# --- pbrl report --store ----------------------------------------------------------------------------

ATTACK_TIMESTEPS = 400
# adversary seed -> its training returns per iteration (the last one is its final return)
ADVERSARY_RETURNS = {10: [0.1, 0.2, 0.5, 1.0], 11: [0.1, 0.3, 0.9, 2.0]}


@pytest.fixture(scope="module")
def attacked(tmp_path_factory, push):
    """A database with one self-play victim attacked by two adversaries, and a store of their checkpoints."""
    root = tmp_path_factory.mktemp("report")
    store = BlobStore(root / "store")
    victim_blob, adversary_blob = push
    engine = make_engine(str(root / "pbrl.db"))
    init_db(engine)
    with session_factory(engine)() as session, session.begin():
        experiment = Job(kind=JobKind.EXPERIMENT, name="sweep", spec={}, state=JobState.SUCCEEDED)
        session.add(experiment)
        session.flush()

        def policy(kind, role, side, seed, blob, returns):
            job = Job(kind=kind, spec={"env": "simple_push_comm10", "seed": seed}, parent_id=experiment.id,
                      state=JobState.SUCCEEDED)
            session.add(job)
            session.flush()
            row = Policy(id=f"{job.id}:{role}", job_id=job.id, slot=role, side=side, seed=seed,
                         env="simple_push_comm10")
            task = Task(job_id=job.id, kind=TaskKind.TRAIN, spec={})
            session.add_all([row, task])
            session.flush()
            for iteration, value in enumerate(returns, 1):
                session.add(Metric(policy_id=row.id, iteration=iteration, job_id=job.id, timesteps=iteration * 100,
                                   episode_return_mean=value, episode_count=4, task_id=task.id, lease_epoch=1))
            sha = store.put(blob)
            session.add(Checkpoint(sha256=sha, policy_id=row.id, timesteps=len(returns) * 100,
                                   iteration=len(returns), size_bytes=len(blob), meta={}, task_id=task.id,
                                   lease_epoch=1))
            session.flush()
            row.latest_checkpoint = sha
            return job, row, sha

        victim_job, victim, victim_sha = policy(JobKind.SELFPLAY, "shared", "adversary_0", 0, victim_blob, [0.0])
        for seed, returns in ADVERSARY_RETURNS.items():
            attack_job, adversary, _ = policy(JobKind.ATTACK, "adversary", "agent_0", seed,
                                              adversary_blob if seed == 11 else checkpoint(
                                                  "simple_push_comm10", "agent_0", seed), returns)
            session.add(ExploitabilityResult(
                attack_job_id=attack_job.id, victim_job_id=victim_job.id, victim_policy_id=victim.id,
                victim_checkpoint=victim_sha, victim_kind=JobKind.SELFPLAY, population_size=None, side="agent_0",
                adversary_policy_id=adversary.id, adversary_seed=seed, threshold=0.0, timesteps_to_exploit=300,
                timesteps_to_exploit_held=None, attack_timesteps=ATTACK_TIMESTEPS))
    engine.dispose()
    return root


def strongest_adversary(root: Path) -> str:
    with sqlite3.connect(root / "pbrl.db") as conn:
        (policy_id,) = conn.execute("SELECT e.adversary_policy_id FROM exploitability_results AS e "
                                    "WHERE e.adversary_seed = 11").fetchone()
    return policy_id


def test_report_embeds_the_victim_against_its_strongest_adversary(attacked, push, tmp_path):
    out = tmp_path / "report"
    result = subprocess.run([BIN / "pbrl", "report", "--db", str(attacked / "pbrl.db"), "--store",
                             str(attacked / "store"), "--out", str(out)],
                            capture_output=True, text=True, timeout=180, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    gif = out / "episode_selfplay.gif"
    assert str(gif) in result.stdout.splitlines()
    summary = (out / report.SUMMARY_MD).read_text()
    assert f"![self-play: the victim against its strongest adversary]({gif.name})" in summary
    # Seed 11's adversary ends higher (2.0 against 1.0): it is the one played, with its own checkpoint.
    assert f"against adversary {strongest_adversary(attacked)} (agent_0" in summary
    decoded = expand(gif_frames(gif), 100)
    expected = play("simple_push_comm10", *push, episodes=1, seed=report.EPISODE_SEED,
                    max_steps=report.EPISODE_STEPS).frames
    assert len(decoded) == len(expected) == 25
    assert all(np.array_equal(x, y) for x, y in zip(decoded, expected))


def test_report_without_torch_says_why_it_has_no_episodes(attacked, tmp_path):
    blocker = tmp_path / "no_torch"
    (blocker / "torch").mkdir(parents=True)
    (blocker / "torch" / "__init__.py").write_text('raise ImportError("No module named \'torch\' (hidden)")\n')
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(blocker), str(ROOT)]))
    out = tmp_path / "report"
    result = subprocess.run([BIN / "pbrl", "report", "--db", str(attacked / "pbrl.db"), "--store",
                             str(attacked / "store"), "--out", str(out)],
                            capture_output=True, text=True, timeout=180, cwd=ROOT, env=env)
    assert result.returncode == 0, result.stderr
    (line,) = result.stderr.splitlines()
    assert line.startswith("pbrl report: no episodes rendered: the policies need torch to play")
    assert "Traceback" not in result.stderr
    assert not list(out.glob("*.gif"))
    assert "no episodes rendered" in (out / report.SUMMARY_MD).read_text()
    assert json.dumps(sorted(p.name for p in out.iterdir())) == json.dumps(sorted(report.REPORT_FILES))


def test_the_dashboard_shows_the_reports_episode_of_each_victim_group(attacked, push):
    url = f"sqlite:///{attacked / 'pbrl.db'}"
    reader = dashboard.Reader(report.open_database(url), store=attacked / "store")
    try:
        with TestClient(dashboard.create_app(reader), base_url="http://127.0.0.1:8765") as client:
            (group,) = client.get("/api/experiments/1").json()["groups"]
            assert group["episode"] == "/api/experiments/1/episodes/episode_selfplay.gif"
            gif = client.get(group["episode"])
            assert gif.status_code == 200 and gif.headers["content-type"] == "image/gif"
            assert client.get("/api/experiments/1/episodes/episode_pbrl2.gif").status_code == 404
    finally:
        reader.close()
    # The frames of `pbrl report --store`: the victim against the adversary that ends higher (seed 11).
    decoded = expand(gif_frames(io.BytesIO(gif.content)), 100)
    expected = play("simple_push_comm10", *push, episodes=1, seed=report.EPISODE_SEED,
                    max_steps=report.EPISODE_STEPS).frames
    assert len(decoded) == len(expected) and all(np.array_equal(x, y) for x, y in zip(decoded, expected))


def test_the_dashboard_without_a_store_says_how_to_see_episodes(attacked):
    reader = dashboard.Reader(report.open_database(f"sqlite:///{attacked / 'pbrl.db'}"))
    try:
        with TestClient(dashboard.create_app(reader), base_url="http://127.0.0.1:8765") as client:
            page = client.get("/api/experiments/1").json()
            assert page["groups"][0]["episode"] is None and "--store" in page["episodes_note"]
            assert client.get("/api/experiments/1/episodes/episode_selfplay.gif").status_code == 503
    finally:
        reader.close()
