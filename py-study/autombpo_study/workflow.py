"""The study as data for workflow/Snakefile: a study config (workflow/study.yaml, or the smoke
check's workflow/check.yaml) names the protocols, each a file of its own (workflow/protocols/),
and this module expands them into the units the Snakefile's rules run and the files each unit
lands. Nothing here runs anything; autombpo_study.unit runs a unit.

A protocol file: `runs` (its run dirs under the study's `out`), `chunk` (seeds an evaluation
unit), `training` (run -> learner seed and --set options), `arms` (arm -> first seed and count,
and either --set options for a fixed schedule, a `controller` as PROTOCOL/RUN/CHECKPOINT with its
`act`, or a PBT `population`; an arm's own `chunk` where it differs, PBT's `member_seeds` where
its members do not run the learner seed + m), `kernels` (the workers' `--kernels`, libtorch by
default), `reeval` (the arms make study-eval evaluates
again), `tables` (the names a unit's machine and cost have in the derived machines.tsv and
durations.tsv: the machine tag rule) and `report` (the module of autombpo_study that writes its tables and plots).

A protocol may also group its arms and training runs into `phases` (phase -> its `training`
runs and `arms`, in the order the phases run; protocol 3). A phase's evaluation unit is then a
phase chunk, PHASE/cK: `chunk` seeds × every arm of the phase on one machine, landing each
arm's chunk files, so that the arms of a seed within a phase share a machine.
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


@dataclass(frozen=True)
class PhaseChunk:
    """The unit PHASE/cK: the chunks of every arm of the phase on one window of `chunk` seeds
    (one chunk an arm, or one a PBT population of the window)."""

    protocol: str
    phase: str
    k: int
    chunks: tuple[Chunk, ...]

    @property
    def unit(self) -> str:
        return f"{self.phase}/c{self.k}"

    @property
    def arms(self) -> list[str]:
        return list(dict.fromkeys(c.arm for c in self.chunks))

    @property
    def seeds(self) -> list[int]:
        return sorted({s for c in self.chunks for s in c.seeds})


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
    phases: dict = field(default_factory=dict)
    # Whose kernels the workers run (autombpo-worker --kernels): protocols 1 and 2 ran libtorch's,
    # protocol 3 runs the worker's own (BENCHMARKS.md, "The worker's own kernels").
    kernels: str = "libtorch"

    def chunks(self, max_seeds: int | None = None) -> list[Chunk]:
        out = []
        for arm, spec in self.arms.items():
            first, count = spec["seeds"]
            count = min(count, max_seeds) if max_seeds else count
            # An arm's own `chunk`: PBT's result file is one population.
            size = spec.get("chunk", self.chunk)
            for k in range(count // size):
                out.append(Chunk(self.name, arm, k, first + k * size, size, spec))
        return out

    def phase_chunks(self, max_seeds: int | None = None) -> list[PhaseChunk]:
        """Every phase's chunks, in the phases' order."""
        chunks = self.chunks(max_seeds)
        out = []
        for phase, spec in self.phases.items():
            arms = spec.get("arms", [])
            if not arms:
                continue
            first, count = self.arms[arms[0]]["seeds"]
            count = min(count, max_seeds) if max_seeds else count
            for k in range(count // self.chunk):
                window = range(first + k * self.chunk, first + (k + 1) * self.chunk)
                members = tuple(c for c in chunks if c.arm in arms and c.first in window)
                out.append(PhaseChunk(self.name, phase, k, members))
        return out

    def priority(self, unit: str) -> int:
        """A unit's rank in the phases' order, the first phase highest (0 outside phases), so that
        no unit of an earlier phase waits while one of a later phase runs; UNIT is a training run
        or a phase chunk PHASE/cK."""
        phase = unit.split("/")[0] if "/" in unit else next(
            (name for name, spec in self.phases.items() if unit in spec.get("training", [])), None)
        order = list(self.phases)
        return len(order) - order.index(phase) if phase in order else 0

    def table_name(self, table: str, unit: str) -> str:
        """A unit's name in machines.tsv or durations.tsv (`tables` in the protocol file)."""
        return self.tables[table].format(unit=unit, name=unit.split("/")[0])


def load_protocol(path: Path) -> Protocol:
    data = yaml.safe_load(Path(path).read_text())
    p = Protocol(name=data["name"], runs=data["runs"], chunk=data["chunk"], training=data.get("training", {}),
                 arms=data.get("arms", {}), reeval=data.get("reeval", []), tables=data["tables"], report=data["report"],
                 phases=data.get("phases", {}), kernels=data.get("kernels", "libtorch"))
    if p.phases:
        check_phases(p, path)
    return p


def check_phases(p: Protocol, path: Path) -> None:
    """Phases cover every arm and training run once, and a phase's arms share their seeds (the
    unit is a window of them); a protocol with phases has no unit outside them."""
    for kind, names in (("arms", p.arms), ("training", p.training)):
        listed = [n for spec in p.phases.values() for n in spec.get(kind, [])]
        if sorted(listed) != sorted(names):
            raise ValueError(f"{path}: its phases' {kind} are not its {kind}, each once")
    for phase, spec in p.phases.items():
        seeds = {tuple(p.arms[a]["seeds"]) for a in spec.get("arms", [])}
        if len(seeds) > 1:
            raise ValueError(f"{path}: phase {phase}'s arms run on different seeds {sorted(seeds)}")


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
        """The arms' chunks the study lands."""
        names = [protocol] if protocol else list(self.protocols)
        return [c for n in names for c in self.protocols[n].chunks(self.max_seeds)]

    def phase_chunks(self, protocol: str | None = None) -> list[PhaseChunk]:
        """The phase chunks the study runs."""
        names = [protocol] if protocol else list(self.protocols)
        return [pc for n in names for pc in self.protocols[n].phase_chunks(self.max_seeds)]

    def phase_chunk(self, protocol: str, phase: str, k: int) -> PhaseChunk:
        for pc in self.phase_chunks(protocol):
            if pc.phase == phase and pc.k == k:
                return pc
        raise KeyError(f"{protocol} has no unit {phase}/c{k} to run")

    def chunked(self) -> list[str]:
        """The protocols whose arms run chunk by chunk (no phases): the Snakefile's `chunk` rule."""
        return [n for n, p in self.protocols.items() if not p.phases]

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
        evaluations = ([pc.unit for pc in self.phase_chunks(protocol)] if self.protocols[protocol].phases else
                       [c.unit for c in self.chunks(protocol)])
        return [*self.protocols[protocol].training, *evaluations]

    def needs(self, c: Chunk | PhaseChunk) -> list[Path]:
        """What a chunk waits for: the reward baseline, and a controller's finished training run;
        a phase chunk, what each of its chunks waits for."""
        if isinstance(c, PhaseChunk):
            return list(dict.fromkeys(p for member in c.chunks for p in self.needs(member)))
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
