"""Made-up study results in the committed file format, shared by the protocol reports' tests: a
chunk file, a return curve ending at a final value, and a controller arm's run with its schedule."""

import json
from pathlib import Path

STEPS = 48  # 6 epochs of 8 hyper-steps in the study preset's config


def write_chunk(results: Path, arm: str, k: int, data: dict) -> None:
    (results / arm).mkdir(parents=True, exist_ok=True)
    (results / arm / f"c{k}.json").write_text(json.dumps(data))


def curve(final: float) -> list[float]:
    return [-1200.0, -900.0, -700.0, -600.0, -550.0, final]


def controller_run(seed: int, final: float, trainings: int) -> dict:
    return {"seed": seed, "returns": curve(final),
            "schedule": {"model_trained": [True] * trainings + [False] * (STEPS - trainings),
                         "real_ratio": [0.05] * STEPS, "policy_updates": [20] * STEPS}}
