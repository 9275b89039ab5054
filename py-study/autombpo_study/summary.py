"""docs/study/summary.json, the study's one summary (its fields: docs/study/SUMMARY.md): the
current protocols' headline numbers, each protocol's report writing its own key and leaving the
others' (protocol 3's once its report has run), and the withdrawn earlier run under `withdrawn`, never at the top level.
"""

from __future__ import annotations

import json
from pathlib import Path

from .stats import clean

SCHEMA = "docs/study/SUMMARY.md"
METHOD = "AutoMBPO"
TOP_LEVEL = ("schema", "method", "env", "preset", "protocol_1", "protocol_2", "protocol_3", "withdrawn")
# The second study run of 2026-12-17 (one PPO seed, held-out seeds 1000-1015; docs/study/README.md,
# "Result"), superseded by protocol 1: its keys live under withdrawn.one_seed_run_2026_12 only.
WITHDRAWN = "one_seed_run_2026_12"
WITHDRAWN_KEYS = (
    "autombpo_final_mean", "autombpo_final_std", "autombpo_finals", "autombpo_seeds", "hyper_episodes",
    "mbpo_final_mean", "mbpo_final_std", "mbpo_finals", "mbpo_seeds", "p_value", "run_dir",
    "training_fifths", "training_run", "welch_df", "welch_t", "hours", "hours_by_phase", "machine",
)
# A row of a protocol's table as the study summary carries it: the protocol's columns and rliable's IQM.
ARM_KEYS = ("n", "final_mean", "final_ci95", "auc_mean", "success_rate", "p_vs_mbpo", "p_vs_best_fixed",
            "iqm", "iqm_ci95")


def headline(rows: dict, rliable_arms: dict, extra: tuple[str, ...] = ()) -> dict:
    """Per arm, the table's columns (and `extra`) and its IQM with the IQM's interval."""
    return {name: {k: (rliable_arms.get(name, {}) if k.startswith("iqm") else row).get(k)
                   for k in (*ARM_KEYS, *extra)}
            for name, row in rows.items()}


def update(path: Path, key: str, section: dict, config: dict) -> dict:
    """Writes `section` under `key` of the study summary at `path`, keeping what else it holds;
    refuses a top-level key the schema does not name (a withdrawn number read as a current one)."""
    study = json.loads(path.read_text()) if path.exists() else {}
    unknown = sorted(set(study) - set(TOP_LEVEL))
    if unknown:
        raise ValueError(f"{path}: top-level keys {unknown} are not in {SCHEMA}")
    study.update(schema=SCHEMA, method=METHOD, env=config["env"]["name"], preset=config["preset"])
    study[key] = clean(section)
    study = {k: study[k] for k in TOP_LEVEL if k in study}
    path.write_text(json.dumps(study, indent=2, allow_nan=False) + "\n")
    return study
