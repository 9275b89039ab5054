"""Writes the `make bench` section of BENCHMARKS.md from one run's JSON lines.

    python3 scripts/bench_table.py RESULTS.jsonl BENCHMARKS.md "MACHINE" "COMMAND"

The section sits between `<!-- make-bench:begin -->` and `<!-- make-bench:end -->` and is
replaced whole on every run; the rest of the file is left as it is.
"""

import datetime
import json
import re
import sys

HOT_LOOPS = {
    "sac-update": "SAC update (batch 256, 256×256)",
    "ensemble-train": "ensemble training step (7×4×200, batch 256)",
    "rollout": "rollout of 100 000 states, k = 1",
}


def fmt_ratio(ratio, target, higher_is_better=True):
    ok = ratio >= target if higher_is_better else ratio <= target
    text = f"{ratio:.2f}×"
    return text if ok else f"**{text}** (misses)"


def main():
    results, path, machine, command = sys.argv[1:5]
    lines = [json.loads(l) for l in open(results) if l.startswith("{")]
    rows = []
    extra = []
    for r in lines:
        fig = r.get("figure")
        if fig in HOT_LOOPS:
            kernels = r.get("kernels", "libtorch")
            rows.append((f"{HOT_LOOPS[fig]}, {kernels} kernels", f"{r['rust_ms']:.2f} ms", f"{r['mbrl_ms']:.2f} ms (mbrl-lib)",
                         fmt_ratio(r["rust_speedup"], 1.5), "≥ 1.5×",
                         f"`compare.py --threads {r['threads']} --rounds {r['rounds']} --kernels {kernels}`"))
    epoch = {r["side"]: r for r in lines if r.get("figure") == "mbpo_epoch"}
    if "rust" in epoch:
        ours = epoch["rust"]
        peer = epoch.get("mbrl")
        peer_text = f"{peer['epoch_seconds']:.1f} s (mbrl-lib, in-process env)" if peer else "not measured"
        ratio = fmt_ratio(peer["epoch_seconds"] / ours["epoch_seconds"], 1.5) if peer else "-"
        rows.append(("paper-hopper MBPO epoch, end to end", f"{ours['epoch_seconds']:.1f} s", peer_text, ratio, "≥ 1.5×",
                     f"`scripts/bench_epoch.sh {ours['threads']}`, `mbpo_epoch_peer.py --threads {ours['threads']}`"))
    envs = {}
    for r in lines:
        if "steps_per_sec" in r and "env" in r:
            envs.setdefault((r["env"], r.get("server_flags", "")), {})[r["figure"]] = r
    for (env, flags), figs in envs.items():
        ref = figs.get("in_process_python")
        server = f"the env server (`{flags}`)" if flags else "the env server"
        for fig, r in figs.items():
            if fig == "in_process_python":
                continue
            target = 0.9 if fig.startswith("server_step_many") else None
            ratio = f"{r['ratio_to_in_process']:.2f}×"
            if target is not None:
                ratio = fmt_ratio(r["ratio_to_in_process"], target)
            if "ratio_range" in r:
                # The lowest and highest round's ratio, each against the in-process loops either side of it.
                lo, hi = r["ratio_range"]
                ratio += f" (rounds {lo:.2f}–{hi:.2f})"
            label = "one step per query" if fig == "server_step" else f"step-many ({fig.rsplit('_', 1)[-1]} envs)"
            rows.append((f"{env} env steps/s through {server}, {label}", f"{r['steps_per_sec']:.0f}/s",
                         f"{ref['steps_per_sec']:.0f}/s (in-process Python loop)" if ref else "-", ratio,
                         "≥ 0.9×" if target else "-", f"`autombpo-bench env --rounds {r.get('rounds', '?')}`"))
    for r in lines:
        if r.get("figure") == "status_round_trip":
            us = r["us_per_query"]
            text = f"{us:.0f} µs" if us <= 160 else f"**{us:.0f} µs** (above)"
            flags = f", server `{r['server_flags']}`" if r.get("server_flags") else ""
            rows.append((f"bare query/reply to the env server ({r['env']} session{flags}, 4-byte status)", text, "-", "-",
                         "115–160 µs (docs/ARCHITECTURE.md §8)", f"`autombpo-bench env --rounds {r['rounds']}`"))
    for r in lines:
        if r.get("figure") == "learner_act_latency":
            ok = r["p99_ms"] < 5.0
            p99 = f"{r['p99_ms']:.2f} ms" if ok else f"**{r['p99_ms']:.2f} ms** (misses)"
            upload = (f", one more uploading {r['upload_mib']} MiB snapshots back to back ({r['snapshots_stored']} stored)"
                      if r.get("upload_mib") else "")
            rows.append((f"learner act latency, {r['workers']} simulated workers every {r['interval_ms']:.0f} ms{upload}",
                         f"p50 {r['p50_ms']:.2f} ms, p99 {p99}", "-", "-", "p99 < 5 ms",
                         f"`autombpo-bench act --workers {r['workers']}"
                         f"{' --upload-mib ' + str(r['upload_mib']) if r.get('upload_mib') else ''}` ({r['requests']} answers)"))
    for r in lines:
        if r.get("figure") == "peak_rss_full_pool":
            ok = r["peak_mib"] < 2048
            peak = f"{r['peak_mib']:.0f} MiB" if ok else f"**{r['peak_mib']:.0f} MiB** (above)"
            rows.append((f"peak RSS, paper-hopper MBPO instance with a full model pool ({r['pool_transitions']:,} "
                         f"transitions at k = 15; {r['after_data_mib']:.0f} MiB after the real data, "
                         f"{r['after_training_mib']:.0f} after model training)", peak, "-", "-", "< 2048 MiB",
                         "`cargo test --release -p autombpo-worker --test memory -- --ignored`"))
    locality = {r["layout"]: r for r in lines if r.get("figure") == "env_step_locality"}
    direct, routed = locality.get("same-host direct link"), locality.get("via the router")
    if direct and routed:
        share = direct["router_share_of_bytes"]
        crossed = f"{100 * share:.2f} %" if share < 0.01 else f"**{100 * share:.1f} %** (above)"
        rows.append(("Hopper env steps/s, worker and env server on one host, router on another (network "
                     f"namespaces): direct link (`--local-env`) against through the router; share of the "
                     f"bytes that crossed the router's link: {crossed} direct, "
                     f"{100 * routed['router_share_of_bytes']:.0f} % routed "
                     f"({direct['router_link_bytes']:,} B against {routed['router_link_bytes']:,} B)",
                     f"{direct['server_step_per_sec']:.0f}/s", f"{routed['server_step_per_sec']:.0f}/s (through the router)",
                     f"{direct['server_step_per_sec'] / routed['server_step_per_sec']:.2f}×", "< 1 % of the bytes cross",
                     "`cargo test -p autombpo-tests --test hosts bench_env_step_locality -- --ignored`"))
    if "rust" in epoch:
        ours = epoch["rust"]
        parts = {k: v for k, v in ours.get("parts", {}).items() if k != "eta_seconds"}
        total = ours["epoch_seconds"]
        extra.append("\n### Where one paper-hopper epoch's time goes (this project)\n")
        extra.append("| part | seconds | share |\n| --- | --- | --- |")
        for name, secs in sorted(parts.items(), key=lambda kv: -kv[1]):
            extra.append(f"| {name.replace('_seconds', '').replace('_', ' ')} | {secs:.1f} | {100 * secs / total:.0f} % |")
        if "mbrl" in epoch and epoch["mbrl"].get("parts"):
            extra.append("\nmbrl-lib's epoch, same parts: " + ", ".join(
                f"{k.replace('_seconds', '').replace('_', ' ')} {v:.1f} s" for k, v in epoch["mbrl"]["parts"].items()))
            theirs = sum(epoch["mbrl"].get("model_epochs", []))
            if ours.get("model_epochs") and theirs:
                per_ours = 1e3 * parts.get("model_training_seconds", 0.0) / ours["model_epochs"]
                per_theirs = 1e3 * epoch["mbrl"]["parts"].get("model_training_seconds", 0.0) / theirs
                extra.append(f"\nModel training ran to holdout convergence {ours['model_epochs']} passes over the data "
                             f"here and {theirs} in mbrl-lib (a random count on each side): {per_ours:.0f} ms per "
                             f"pass here, {per_theirs:.0f} ms there ({per_theirs / per_ours:.2f}×).")
        mem = ours.get("peak_rss_mib", {})
        if mem:
            extra.append("\n### Peak resident memory of each process (same epoch)\n")
            extra.append("| process | peak RSS |\n| --- | --- |")
            for name, mib in mem.items():
                extra.append(f"| {name.replace('_', ' ')} | {mib} MiB |")
    day = datetime.date.today().isoformat()
    short_machine = machine.split(",")[0] + ", " + machine.split(",")[2].strip() if machine.count(",") >= 2 else machine
    section = [
        "<!-- make-bench:begin -->",
        "## `make bench` (one interleaved run)",
        "",
        f"`{command}`, {day}, {machine}. Every row's two sides ran in this one run, alternating where",
        "a figure has rounds; ratios are the peer's time over this project's (higher is better). An env",
        "stepping ratio is the median over rounds of each round's rate over the mean of the in-process",
        "loops run just before and just after it; the range is the lowest and highest round.",
        "Commands are relative to the repository root (`tools/bench/peer/` for the Python peers).",
        "",
        "| figure | this project | peer | ratio | target | machine | date | command |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
        *[f"| {' | '.join(row[:5])} | {short_machine} | {day} | {row[5]} |" for row in rows],
        *extra,
        "<!-- make-bench:end -->",
    ]
    text = open(path).read()
    block = "\n".join(section) + "\n"
    pattern = re.compile(r"<!-- make-bench:begin -->.*?<!-- make-bench:end -->\n?", re.S)
    if pattern.search(text):
        text = pattern.sub(lambda _: block, text)
    else:
        head, sep, rest = text.partition("\n## ")
        text = head.rstrip("\n") + "\n\n" + block + ("\n## " + rest if sep else "")
    open(path, "w").write(text)


if __name__ == "__main__":
    main()
