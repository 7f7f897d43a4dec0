"""`pbrl quickstart`: a miniature of the paper's experiment, in this one process.

One self-play victim and one PBRL-2 victim (aggressor protagonist) on Simple Push comm50, each
attacked by a fresh adversary controlling the defender for twice the victim's timesteps; then the
exploitability table. Every run resumes from its checkpoints, so re-running continues where the
last run stopped and, once everything is done, only prints the table again.
"""

from __future__ import annotations

from pathlib import Path

from worker.training import train_local

ENV = "simple_push_comm50"
VICTIM_TIMESTEPS = 150_000
ATTACK_TIMESTEPS = 2 * VICTIM_TIMESTEPS


def run_quickstart(out_dir: str | Path = "runs/quickstart", seed: int = 0, progress: bool = True) -> list[dict]:
    """Train both victims, attack both, print and return the exploitability rows."""
    out = Path(out_dir)
    victims = {
        "self-play": train_local("selfplay", ENV, VICTIM_TIMESTEPS, seed=seed, preset="fast",
                                 out_dir=out / "victim-selfplay", progress=progress)["policies"]["adversary_0"],
        "PBRL-2": train_local("pbrl", ENV, VICTIM_TIMESTEPS, seed=seed, preset="fast", opponents=2, side="aggressor",
                              out_dir=out / "victim-pbrl2", progress=progress)["policies"]["protagonist"],
    }
    rows = []
    for kind, victim in victims.items():
        name = kind.lower().replace("-", "")
        attack = train_local("attack", ENV, ATTACK_TIMESTEPS, seed=seed + 100, preset="fast", side="defender",
                             victim=victim["checkpoint"], out_dir=out / f"attack-{name}", progress=progress)
        rows.append({"victim": kind, "victim_timesteps": victim["timesteps"], "threshold": attack["threshold"],
                     "timesteps_to_exploit": attack["timesteps_to_exploit"]})

    print(f"\nExploitability on {ENV} (adversary = defender, {ATTACK_TIMESTEPS:,d} attack timesteps; runs in {out}/)")
    print(f"{'victim':12s} {'victim steps':>12s} {'threshold':>10s} {'timesteps to exploit':>22s}")
    for row in rows:
        exploited = row["timesteps_to_exploit"]
        print(f"{row['victim']:12s} {row['victim_timesteps']:12,d} {row['threshold']:10.3f} "
              f"{(f'{exploited:,d}' if exploited is not None else 'not exploited'):>22s}")
    return rows
