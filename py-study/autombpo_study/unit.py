"""One unit of the study, as workflow/Snakefile's rules run it: a recorded fixed schedule (the
reward baseline or a grid cell), a training run, an arm's chunk of seeds, a phase's chunk (every
arm of a phase on the same seeds, protocol 3), or a chunk evaluated again (make study-eval).
Each unit runs a learner, an env server and a worker of its own on a free loopback port, so
several run at once on one machine; its run dir under the study's `out` lets an interrupted unit
resume, and its result lands in docs/study/ by rename, whole or not at all, with the unit's own
record (the machine and seconds of its run) beside it.

    python -m autombpo_study.unit CONFIG_JSON record NAME | train PROTOCOL RUN | chunk PROTOCOL ARM K |
                                   phase PROTOCOL PHASE K | reeval PROTOCOL ARM K | compare |
                                   tables PROTOCOL | report | grid | check-config
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from pathlib import Path

from . import grid, machine, protocol1, protocol2, protocol3, reeval
from .results import training_episodes
from .workflow import Chunk, PhaseChunk, Study

ROOT = Path(__file__).resolve().parents[2]


def write_atomic(path: Path, text: str) -> None:
    """Whole or not at all, also on a shared filesystem: units on several nodes land at once."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


def copy_atomic(src: Path, dst: Path) -> None:
    write_atomic(dst, src.read_text())


class Runner:
    def __init__(self, study: Study):
        self.study = study
        cfg = study.config
        self.bin = study.root / cfg["bin"]
        self.preset = cfg["preset"]
        self.slots = int(cfg.get("slots", 2))
        self.resolved = self.learner_output("config", "--preset", self.preset)
        self.baseline = study.study / "record" / "baseline.json"
        # The study's secure router's bundles (autombpo_study.router), else each unit its own
        # router on loopback without credentials: for one machine only.
        self.router = Path(cfg["router_bundles"]) if cfg.get("router_bundles") else None
        self.kernels = "libtorch"

    def learner_output(self, *args: str) -> str:
        return subprocess.run([str(self.bin / "autombpo-learner"), *args], capture_output=True, text=True,
                              check=True).stdout

    def check_protocol(self, protocol: str) -> None:
        """A protocol names its preset's resolved config by hash: a different one is another study.
        Every unit of a protocol starts here, and its runs then use the protocol's kernels."""
        self.kernels = self.study.protocols[protocol].kernels
        want = (self.study.docs(protocol) / "config.sha256").read_text().split()[0]
        got = hashlib.sha256(self.resolved.encode()).hexdigest()
        if want != got:
            sys.exit(f"study: the resolved {self.preset} config ({got}) is not {protocol}'s ({want}): write a new protocol")

    def check_record(self) -> None:
        """The recorded fixed schedules depend on the env and the MBPO core only ([hyper],
        [learner] and [pbt] are the controller's): another of those is another record."""
        recorded = self.study.study / "record" / "config.toml"
        if fixed_part(recorded.read_text()) != fixed_part(self.resolved):
            sys.exit(f"study: {recorded.parent} holds runs of another env or MBPO config: start a new record")

    def run(self, tag: str, args: list[str], slots: int | None = None) -> int:
        """One learner run with its env server and worker, each slot on one libtorch thread (a
        run's returns are then the same bits on any number of slots); its wall seconds."""
        if self.router is None and os.environ.get("SLURM_JOB_ID"):
            sys.exit("study: a unit in a Slurm job shares its node, so it needs the study's secure router: run "
                     "the workflow through `python -m autombpo_study.router` (deploy/README.md, \"The study on Slurm\")")
        slots = slots or self.slots
        # Room for every slot's training env and evaluation envs at once (PBT's 8 members need
        # more than the server's default of 64).
        eval_episodes = tomllib.loads(self.resolved)["env"]["eval_episodes"]
        envs = max(64, slots * (1 + eval_episodes))
        logs = self.study.out / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        run = f"study-{tag}"
        started = time.monotonic()
        procs: list[subprocess.Popen] = []

        def start(name: str, cmd: list[str]) -> subprocess.Popen:
            with (logs / f"{name}-{tag}.log").open("a") as log:
                procs.append(subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT))
            return procs[-1]

        env_server = [str(Path(sys.prefix) / "bin" / "autombpo-env-server"), "--id", f"{run}-env", "--max-envs", str(envs)]
        worker = [str(self.bin / "autombpo-worker"), "--run", run, "--id", f"{run}-worker", "--slots", str(slots),
                  "--threads", str(slots), *(["--kernels", self.kernels] if self.kernels != "libtorch" else [])]
        monitor = [str(self.bin / "autombpo-monitor"), "--run", run, "--until-learner-exits"]
        sockets = None
        try:
            if self.router is None:
                port = free_port()
                endpoint = f"tcp/127.0.0.1:{port}"
                learner = start("learner", [str(self.bin / "autombpo-learner"), *args, "--run", run,
                                            "--zenoh-mode", "router", "--listen", endpoint])
                wait_for_port(port, learner, deadline=time.monotonic() + 60)
                start("env", [*env_server, "--connect", endpoint, "--mode", "client"])
                start("worker", [*worker, "--connect", endpoint, "--zenoh-mode", "client"])
                procs.append(subprocess.Popen([*monitor, "--connect", endpoint, "--zenoh-mode", "client"]))
            else:
                # Behind the study's router (autombpo_study.router): each process logs in with its
                # role's bundle, and the env server's steps go over an owner-only unix socket.
                sockets = tempfile.mkdtemp(prefix="autombpo-study-")
                local = f"unixsock-stream/{sockets}/env.sock"
                learner = start("learner", [str(self.bin / "autombpo-learner"), *args, "--run", run,
                                            "--zenoh-config", str(self.router / "learner" / "learner.json5")])
                start("env", [*env_server, "--config", str(self.router / "envserver" / "envserver.json5"),
                              "--local-listen", local])
                start("worker", [*worker, "--zenoh-config", str(self.router / "worker" / "worker.json5"),
                                 "--local-env", local])
                procs.append(subprocess.Popen([*monitor, "--zenoh-config", str(self.router / "monitor" / "monitor.json5")]))
            if learner.wait() != 0:
                log = (logs / f"learner-{tag}.log").read_text().splitlines()
                sys.exit(f"study: the learner of {run} failed:\n" + "\n".join(log[-20:]))
        finally:
            for p in procs:
                p.terminate()
            for p in procs:
                p.wait()
            if sockets:
                shutil.rmtree(sockets, ignore_errors=True)
        return round(time.monotonic() - started)

    def record(self, name: str, runs: int, sets: list[str]) -> None:
        """A recorded fixed schedule (baseline, grid-CELL) on the preset's first seeds."""
        self.check_record()
        out = self.study.out / ("train" if name == "baseline" else f"grid/{name.removeprefix('grid-')}")
        self.fixed(name, out, ["--runs", str(runs), *set_args(sets)])
        copy_atomic(out / "baseline.json", self.study.study / "record" / f"{name}.json")

    def fixed(self, tag: str, out: Path, args: list[str]) -> int:
        resume = ["--resume"] if (out / "baseline" / "state.json").exists() else []
        return self.run(tag, ["baseline", "--preset", self.preset, "--run-dir", str(out),
                              "--set", "mbpo.checkpoint_every=1", *args, *resume])

    def train(self, protocol: str, name: str) -> None:
        """A training run, resumed from its run dir or else from its kit in the repository, which
        follows every finished hyper-episode and stage while it runs."""
        self.check_protocol(protocol)
        spec = self.study.protocols[protocol].training[name]
        out = self.study.out / self.study.protocols[protocol].runs / name
        kit = self.study.docs(protocol) / name
        kit_restore(out, kit, self.baseline)
        attempts = kit / "attempts.json"
        machines = json.loads(attempts.read_text()) if attempts.exists() else []
        if finished(out):
            kit_save(out, kit)
            return write_record(self.study.record(protocol, name), machines, [])
        write_atomic(attempts, json.dumps([*machines, self.machine()]) + "\n")
        stop = threading.Event()
        follower = threading.Thread(target=kit_follow, args=(out, kit, stop), daemon=True)
        follower.start()
        try:
            if (out / "state.json").exists():
                seconds = self.run(f"{protocol}-{name}", ["train", "--resume", str(out)])
            else:
                out.mkdir(parents=True, exist_ok=True)
                shutil.copy(self.baseline, out / "baseline.json")
                seconds = self.run(f"{protocol}-{name}", ["train", "--preset", self.preset, "--run-dir", str(out),
                                                          "--seed", str(spec["seed"]), *set_args(spec.get("set", []))])
        finally:
            stop.set()
            follower.join()
        kit_save(out, kit)
        write_record(self.study.record(protocol, name), json.loads(attempts.read_text()), [seconds])

    def chunk(self, c: Chunk) -> None:
        self.check_protocol(c.protocol)
        out = self.study.out / self.study.protocols[c.protocol].runs / "arms" / c.arm / f"c{c.k}"
        seconds = run_arm(self, c, out)
        copy_atomic(out / RESULT_FILE[c.kind], self.study.result(c))
        write_record(self.study.record(c.protocol, c.unit), [self.machine()], [seconds])

    def pbt(self, tag: str, c: Chunk, out: Path) -> int:
        """A PBT population on the chunk's first seed, resumed from its run dir; the arm's --set
        options choose its rules (protocol 3's) and `member_seeds` its members' seeds."""
        if (out / "state.json").exists():
            args = ["pbt", "--resume", str(out)]
        else:
            args = ["pbt", "--preset", self.preset, "--population", str(c.spec["population"]), "--seed", str(c.first),
                    "--run-dir", str(out), "--set", "mbpo.checkpoint_every=1", *set_args(pbt_sets(c))]
        # Members wait for each other at every epoch's end: each needs a slot of its own.
        return self.run(tag, args, slots=c.spec["population"])

    def evaluate(self, tag: str, c: Chunk, out: Path) -> int:
        """A controller on the chunk's seeds; an interrupted evaluation starts over (its episodes
        are not checkpointed)."""
        protocol, run, checkpoint = c.controller()
        shutil.rmtree(out, ignore_errors=True)
        act = ["--act", c.spec["act"]] if "act" in c.spec else []
        return self.run(tag, ["eval", "--preset", self.preset, "--controller",
                              str(self.study.docs(protocol) / run / "checkpoints" / f"{checkpoint}.ot"),
                              "--controller-only", "--seeds", ",".join(map(str, c.seeds)), "--run-dir", str(out),
                              "--baseline", str(self.baseline), *act, *set_args(c.spec.get("set", []))])

    def reeval(self, c: Chunk) -> None:
        """The chunk again, checked bit for bit against its committed result; other bits fail it
        only on the machine that made it (another CPU dispatches other kernels)."""
        self.check_protocol(c.protocol)
        out = self.study.out / "reeval" / c.protocol / c.arm / f"c{c.k}"
        self.evaluate(f"reeval-{c.protocol}-{c.arm}-c{c.k}", c, out)
        here = self.machine()
        made = machine.made_on(self.study.docs(c.protocol), c.unit)
        same = reeval.same(self.study.result(c), out / "eval.json")
        verdict = {"unit": c.unit, "same": same, "made_on": made, "machine": here}
        if not same and made == here:
            sys.exit(f"study: reeval {c.protocol} {c.unit}: other returns on the machine that made them ({here}): "
                     "not reproducible")
        print(f"study: reeval {c.protocol} {c.unit}: " + ("the same returns, bit for bit" if same else
              f"other bits: made on {made or 'a machine not recorded'}, re-evaluated on {here}"))
        write_atomic(out / "verdict.json", json.dumps(verdict) + "\n")

    def machine(self) -> str:
        return machine.machine(self.study.study / "machines")


# The file an arm's run dir holds its result in, by the arm's kind.
RESULT_FILE = {"fixed": "baseline.json", "controller": "eval.json", "pbt": "pbt.json"}


def run_arm(runner: Runner, c: Chunk, out: Path) -> int:
    """One arm's chunk in run dir `out` (its result: `out / RESULT_FILE[c.kind]`); its seconds."""
    tag = f"{c.protocol}-{c.arm}-c{c.k}"
    if c.kind == "fixed":
        return runner.fixed(tag, out, ["--runs", str(c.count), "--seed", str(c.first), *set_args(c.spec.get("set", []))])
    if c.kind == "pbt":
        return runner.pbt(tag, c, out)
    return runner.evaluate(tag, c, out)


def phase(runner: Runner, pc: PhaseChunk) -> None:
    """A phase chunk: every arm's chunk on this machine, one after another, landing together with
    the unit's machine, code commit and each arm's config hash (PROTOCOL-3.md, "How it runs").
    Its run dir keeps the finished arms for a resume on the same machine only; begun on another,
    the chunk runs again whole from its seeds (another CPU makes other bits)."""
    study = runner.study
    runner.check_protocol(pc.protocol)
    out = study.out / study.protocols[pc.protocol].runs / "phases" / pc.phase / f"c{pc.k}"
    here = runner.machine()
    began, done_path = out / "machine", out / "finished.json"
    done = json.loads(done_path.read_text()) if done_path.exists() else {}
    if began.exists() and began.read_text().strip() != here:
        # RUNS.md lists what is discarded here.
        print(f"study: {pc.protocol} {pc.unit} began on {began.read_text().strip()}: its finished chunks "
              f"({', '.join(done) or 'none'}) discarded, run again whole on {here}")
        shutil.rmtree(out)
        done = {}
    write_atomic(began, here + "\n")
    for c in pc.chunks:
        if c.unit in done:
            continue
        done[c.unit] = run_arm(runner, c, out / c.arm / f"c{c.k}")
        write_atomic(done_path, json.dumps(done) + "\n")
    landed = {"unit": pc.unit, "machine": here, "commit": code_commit(), "kernels": runner.kernels}
    for c in pc.chunks:
        made = out / c.arm / f"c{c.k}" / RESULT_FILE[c.kind]
        sets = pbt_sets(c) if c.kind == "pbt" else c.spec.get("set", [])
        config = runner.learner_output("config", "--preset", runner.preset, *set_args(sets))
        result = json.loads(made.read_text())
        result["landed"] = {**landed, "config_sha256": hashlib.sha256(config.encode()).hexdigest()}
        write_atomic(study.result(c), json.dumps(result) + "\n")
    write_record(study.record(pc.protocol, pc.unit), [here], [sum(done.values())])


def code_commit() -> str | None:
    """The checkout's commit; a unit run from outside a checkout names none (RUNS.md then does)."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    return out.stdout.strip()


def finished(run: Path) -> bool:
    return (run / "state.json").exists() and json.loads((run / "state.json").read_text()).get("finished") is True


def fixed_part(config: str) -> str:
    keep, out = True, []
    for line in config.splitlines():
        if line.startswith("["):
            keep = not line.startswith(("[hyper", "[learner", "[pbt"))
        if keep:
            out.append(line)
    return "\n".join(out)


def pbt_sets(c: Chunk) -> list[str]:
    """A PBT arm's --set options, with its members' seeds where the arm gives them: member 0 on
    the population's seed, member m = 1.. on member_seeds + (m − 1)·(the arm's seed count) + K
    for population K (PROTOCOL-3.md, "PBT"), so that no two populations share a member seed."""
    sets = list(c.spec.get("set", []))
    if "member_seeds" in c.spec:
        stride = c.spec["seeds"][1]
        members = [c.first, *(c.spec["member_seeds"] + (m - 1) * stride + c.k for m in range(1, c.spec["population"]))]
        sets.append(f"pbt.member_seeds=[{','.join(map(str, members))}]")
    return sets


def set_args(sets: list[str]) -> list[str]:
    return [a for s in sets for a in ("--set", s)]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_port(port: int, learner: subprocess.Popen, deadline: float) -> None:
    while time.monotonic() < deadline and learner.poll() is None:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    sys.exit(f"study: the learner did not open port {port}")


def write_record(path: Path, machines: list[str], seconds: list[int]) -> None:
    write_atomic(path, json.dumps({"machines": machines, "seconds": seconds}) + "\n")


def tables(study: Study, protocol: str) -> None:
    """machines.tsv and durations.tsv from the units' records (a unit's machines in the order it
    ran; the report takes a unit's last)."""
    p = study.protocols[protocol]
    folder = study.docs(protocol) / "units"
    found = sorted(str(f.relative_to(folder).with_suffix("")) for f in folder.rglob("*.json"))
    order = [u for u in study.units(protocol) if u in found] + [u for u in found if u not in study.units(protocol)]
    machines, durations = [], []
    for unit in order:
        record = json.loads((folder / f"{unit}.json").read_text())
        machines += [f"{p.table_name('machines', unit)}\t{m}\n" for m in record["machines"]]
        durations += [f"{p.table_name('durations', unit)}\t{s}\n" for s in record["seconds"]]
    write_atomic(study.docs(protocol) / "machines.tsv", "".join(machines))
    write_atomic(study.docs(protocol) / "durations.tsv", "".join(durations))


# ---- a training run's kit in the repository: what `train --resume` needs on a fresh machine ----

def kit_save(run: Path, kit: Path) -> None:
    (kit / "checkpoints").mkdir(parents=True, exist_ok=True)
    for name in ("state.json", "stages.jsonl", "config.toml"):
        if (run / name).exists():
            copy_atomic(run / name, kit / name)
    for f in (run / "checkpoints").glob("*"):
        if f.is_file():
            shutil.copy(f, kit / "checkpoints" / f.name)
    kit_trajectories(run, kit)
    if (run / "config.toml").exists():
        training_episodes(run, kit / "episodes.jsonl")


def kit_trajectories(run: Path, kit: Path) -> None:
    """The finished episodes of the stage in progress (7 KB each), so that a fresh machine
    resumes mid-stage: the learner loads only the complete trajectories planned for its stage.
    The kit drops them once their stage is done, except RoR's: its resumed learner refills its
    replay memory from every earlier stage's trajectories."""
    if not (run / "state.json").exists() or not (run / "config.toml").exists():
        return
    learner = tomllib.loads((run / "config.toml").read_text())["learner"]
    first = json.loads((run / "state.json").read_text())["stage"] * learner["episodes_per_stage"]
    if learner.get("algorithm") == "ror":
        first = 0
    folder = kit / "trajectories"
    folder.mkdir(parents=True, exist_ok=True)
    for f in [*folder.glob("ep*.bin"), *(run / "trajectories").glob("ep*.bin")]:
        if int(f.name[2:8]) < first:
            (folder / f.name).unlink(missing_ok=True)
        elif not f.name.endswith("-incomplete.bin") and not (folder / f.name).exists():
            shutil.copy(f, folder / f.name)
    if not any(folder.iterdir()):
        folder.rmdir()


def kit_restore(run: Path, kit: Path, baseline: Path) -> None:
    if (run / "state.json").exists() or not (kit / "state.json").exists():
        return
    shutil.copytree(kit, run, dirs_exist_ok=True, ignore=shutil.ignore_patterns("episodes.jsonl", "attempts.json"))
    shutil.copy(baseline, run / "baseline.json")
    print(f"study: {kit.name} restored from {kit}")


def kit_follow(run: Path, kit: Path, stop: threading.Event) -> None:
    seen = None
    while not stop.wait(20):
        now = sorted(p.name for p in (run / "trajectories").glob("ep*.bin")) if (run / "trajectories").is_dir() else []
        stages = (run / "stages.jsonl").read_text() if (run / "stages.jsonl").exists() else None
        kit_stages = (kit / "stages.jsonl").read_text() if (kit / "stages.jsonl").exists() else None
        if (stages is not None and stages != kit_stages) or now != seen:
            kit_save(run, kit)
        seen = now


def compare(study: Study) -> None:
    """Per protocol, its re-evaluated arms that another machine made, compared with the
    committed results (REEVAL/compare.json; an arm is compared once, on all its chunks)."""
    for protocol in study.protocols:
        folder = study.out / "reeval" / protocol
        verdicts = [json.loads(f.read_text()) for f in folder.glob("*/c*/verdict.json")]
        elsewhere = sorted({v["unit"].split("/")[0] for v in verdicts if not v["same"]})
        if elsewhere:
            result = reeval.compare(study.docs(protocol), folder, elsewhere)
            write_atomic(folder / "compare.json", json.dumps(result, indent=1) + "\n")
            print(f"study: {protocol}'s results made on another machine, compared ({folder}/compare.json):")
            print(reeval.compare_table(result))


REPORTS = {"protocol1": protocol1.report, "protocol2": protocol2.report, "protocol3": protocol3.report}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("config", help="the study config as JSON (workflow/Snakefile passes its own)")
    parser.add_argument("command", choices=["record", "train", "chunk", "phase", "reeval", "compare", "tables", "report",
                                            "grid", "check-config"])
    parser.add_argument("names", nargs="*")
    args = parser.parse_args()
    study = Study(json.loads(args.config), ROOT)
    # Snakemake and Slurm stop a job with SIGTERM: the unit's processes go with it.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    if args.command == "tables":
        return tables(study, args.names[0])
    if args.command == "compare":
        return compare(study)
    if args.command == "grid":
        return write_atomic(study.study / "grid.md", grid.table(study.study / "record"))
    if args.command == "report":
        # One job for every protocol: each report also writes its part of docs/study/summary.json.
        for name, p in study.protocols.items():
            docs = study.docs(name)
            REPORTS[p.report](docs, docs / "durations.tsv", draw=True)
        return None
    runner = Runner(study)
    if args.command == "check-config":
        write_atomic(study.study / "record" / "config.toml", runner.resolved)
        for name in study.protocols:
            digest = hashlib.sha256(runner.resolved.encode()).hexdigest()
            write_atomic(study.docs(name) / "config.sha256", f"{digest}  -\n")
    elif args.command == "record":
        name = args.names[0]
        sets = study.grid[name.removeprefix("grid-")] if name.startswith("grid-") else []
        runs = study.config["grid"]["seeds"] if name.startswith("grid-") else \
            tomllib.loads(runner.resolved)["learner"]["baseline_runs"]
        runner.record(name, runs, sets)
    elif args.command == "train":
        runner.train(*args.names)
    elif args.command == "phase":
        protocol, name, k = args.names
        phase(runner, study.phase_chunk(protocol, name, int(k)))
    else:
        protocol, arm, k = args.names
        c = study.chunk(protocol, arm, int(k))
        runner.chunk(c) if args.command == "chunk" else runner.reeval(c)


if __name__ == "__main__":
    main()
