"""The study as data for workflow/Snakefile: a study config (workflow/study.yaml, or the smoke
check's workflow/check.yaml) names the protocols, each a file of its own (workflow/protocols/),
and this module expands them into the units the Snakefile's rules run and the files each unit
lands. Nothing here runs anything; autombpo_study.unit runs a unit.

A protocol file: `runs` (its run dirs under the study's `out`), `chunk` (seeds an evaluation
unit), `training` (run -> learner seed and --set options), `arms` (arm -> first seed and count,
and either --set options for a fixed schedule, a `controller` as PROTOCOL/RUN/CHECKPOINT with its
`act`, or a PBT `population`), `reeval` (the arms make study-eval evaluates again), `tables` (the
names a unit's machine and cost have in the derived machines.tsv and durations.tsv: the machine
tag rule) and `report` (the module of autombpo_study that writes its tables and plots).
"""

from __future__ import annotations


from dataclasses import dataclass, field
from pathlib import Path

import yaml


@dataclass(frozen=True)
class Chunk:
    """`chunk` seeds of one arm from `first`: the unit ARM/cK."""

    protocol: str
    arm: str
    k: int
    first: int
    count: int
    spec: dict = field(hash=False, compare=False)

    @property
    def unit(self) -> str:
        return f"{self.arm}/c{self.k}"

    @property
    def seeds(self) -> list[int]:
        return list(range(self.first, self.first + self.count))

    @property
    def kind(self) -> str:
        return "pbt" if "population" in self.spec else "controller" if "controller" in self.spec else "fixed"

    def controller(self) -> tuple[str, str, str]:
        """(protocol, training run, checkpoint stem) of a controller arm."""
        protocol, run, checkpoint = self.spec["controller"].split("/")
        return protocol, run, checkpoint


@dataclass
class Protocol:
    name: str
    runs: str
    chunk: int
    training: dict
    arms: dict
    reeval: list
    tables: dict
    report: str

    def chunks(self, max_seeds: int | None = None) -> list[Chunk]:
        out = []
        for arm, spec in self.arms.items():
            first, count = spec["seeds"]
            count = min(count, max_seeds) if max_seeds else count
            for k in range(count // self.chunk):
                out.append(Chunk(self.name, arm, k, first + k * self.chunk, self.chunk, spec))
        return out

    def table_name(self, table: str, unit: str) -> str:
        """A unit's name in machines.tsv or durations.tsv (`tables` in the protocol file)."""
        return self.tables[table].format(unit=unit, name=unit.split("/")[0])


def load_protocol(path: Path) -> Protocol:
    data = yaml.safe_load(Path(path).read_text())
    return Protocol(name=data["name"], runs=data["runs"], chunk=data["chunk"], training=data.get("training", {}),
                    arms=data.get("arms", {}), reeval=data.get("reeval", []), tables=data["tables"], report=data["report"])


def grid_cells(grid: dict | None) -> dict[str, list[str]]:
    """Grid cell name -> its --set options (the headroom grid of fixed schedules)."""
    if not grid:
        return {}
    return {f"b{b}-g{g}-m{m}": [f"mbpo.fixed.real_ratio={b}", f"mbpo.fixed.policy_updates={g}",
                                f"mbpo.fixed_model_train_every={m}"]
            for b in grid["real_ratio"] for g in grid["policy_updates"] for m in grid["model_train_every"]}


class Study:
    """A study config with its protocols, resolved against the repository root."""

    def __init__(self, config: dict, root: Path):
        self.config = config
        self.root = root
        self.study = root / config["study"]
        self.out = root / config["out"]
        self.protocols = {p.name: p for p in (load_protocol(root / f) for f in config["protocols"])}
        self.max_seeds = config.get("max_seeds")
        self.grid = grid_cells(config.get("grid"))

    def docs(self, protocol: str) -> Path:
        return self.study / protocol

    def chunks(self, protocol: str | None = None) -> list[Chunk]:
        names = [protocol] if protocol else list(self.protocols)
        return [c for n in names for c in self.protocols[n].chunks(self.max_seeds)]

    def chunk(self, protocol: str, arm: str, k: int) -> Chunk:
        for c in self.chunks(protocol):
            if c.arm == arm and c.k == k:
                return c
        raise KeyError(f"{protocol} has no unit {arm}/c{k}")

    def result(self, c: Chunk) -> Path:
        return self.docs(c.protocol) / "results" / c.arm / f"c{c.k}.json"

    def record(self, protocol: str, unit: str) -> Path:
        """The unit's own record: the machines and the seconds of its runs (autombpo_study.unit)."""
        return self.docs(protocol) / "units" / f"{unit}.json"

    def units(self, protocol: str) -> list[str]:
        return [*self.protocols[protocol].training, *(c.unit for c in self.chunks(protocol))]

    def needs(self, c: Chunk) -> list[Path]:
        """What a chunk waits for: the reward baseline, and a controller's finished training run."""
        out = [self.study / "record" / "baseline.json", self.docs(c.protocol) / "config.sha256"]
        if c.kind == "controller":
            protocol, run, _ = c.controller()
            out.append(self.record(protocol, run))
        return out

    def reports(self) -> list[Path]:
        return [self.docs(p) / name for p in self.protocols for name in ("summary.json", "table.md")]

    def targets(self) -> list[Path]:
        """Every committed file the study lands: a missing one reruns its unit, and the tables
        and reports after it (Snakemake makes no input of a job that need not run)."""
        out = [*self.reports(), *self.tables()]
        for p in self.protocols:
            out += [self.record(p, u) for u in self.units(p)]
        out += [self.result(c) for c in self.chunks()]
        if self.grid:
            out.append(self.study / "grid.md")
        return out

    def tables(self) -> list[Path]:
        return [self.docs(p) / t for p in self.protocols for t in ("machines.tsv", "durations.tsv")]

    def reeval_chunks(self) -> list[Chunk]:
        """The chunks make study-eval evaluates again: the named arms' committed ones."""
        return [c for p in self.protocols.values() for c in self.chunks(p.name)
                if c.arm in p.reeval and self.result(c).exists()]
