"""The run's report: one table per setting (mean +- std over seeds, wall and CPU time), its
Markdown and bar plot, and the paper's findings checked against the rows."""
from __future__ import annotations

import statistics
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence

from st3d_plugin.fileio import atomic_write_text
from st3d_plugin.run.presets import FRAME_KEYS, METRICS, SETTINGS, RunPreset, Setting
from st3d_plugin.run.registry import get_step
from st3d_plugin.sim.presets import preset_frames


def clock(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 60}:{seconds % 60:02d}"


def _mean_std(values: Sequence[float]) -> str:
    if len(values) == 1:
        return f"{values[0]:.2f}"
    return f"{statistics.mean(values):.2f} ± {statistics.stdev(values):.2f}"


def _frames_line(setting: Setting, preset: RunPreset, counts: Mapping[str, int]) -> str:
    sizes = preset_frames(setting.sim_preset, preset.sim_size)
    what = {"SOURCE_TRAIN": "source train", "TARGET_TRAIN": "target train (unlabelled)",
            "VAL": "target val"}
    parts = [f"{what[key]} {counts[key]} of {sizes[split]}"
             for key, split in zip(FRAME_KEYS, ("train", "train", "val"))]
    return (f"frames: {', '.join(parts)} (the first frames of the {preset.sim_size} "
            f"{setting.sim_preset} preset)")


def setting_summary(name: str, preset: RunPreset, runs: Sequence[Any]) -> Dict[str, Any]:
    """One setting's rows over its seeds: per-seed AP and step wall times."""
    setting = SETTINGS[name]
    rows = []
    for method in preset.methods:
        results = [r.results[method] for r in runs]
        rows.append({"method": method, "label": get_step(method).label,
                     **{label: [res["ap"][label] for res in results] for label, _ in METRICS},
                     "wall_s": [res["wall_s"] for res in results],
                     "cpu_s": [res["cpu_s"] for res in results]})
    # rows that start from the source model share it; a ladder of other rows has none (0)
    source_s = [r.results["source"]["wall_s"] if "source" in r.results else 0.0 for r in runs]
    total_s = [sum(res["wall_s"] for res in r.results.values()) for r in runs]
    return {"setting": name, "title": setting.title, "seeds": [r.seed for r in runs],
            "frames": _frames_line(setting, preset, runs[0].data.counts),
            "epochs": dict(preset.epochs), "rows": rows, "source_wall_s": source_s,
            "total_wall_s": total_s}


def _caption(summary: Mapping[str, Any]) -> List[str]:
    seeds = summary["seeds"]
    seed_text = f"seed {seeds[0]}" if len(seeds) == 1 else \
        f"mean ± std over seeds {seeds}"
    epochs = summary["epochs"]
    return [f"{summary['title']} ({summary['setting']}): Car AP R40, moderate, IoU 0.7; "
            f"{seed_text}",
            summary["frames"],
            f"epochs: source {epochs['SOURCE']}, each LD stage {epochs['LD_STAGE']}, "
            f"self-training {epochs['SELF_TRAIN']}, oracle {epochs['ORACLE']}"]


def _cells(summary: Mapping[str, Any]) -> List[List[str]]:
    rows = [["method", "AP_BEV", "AP_3D", "wall time", "CPU time"]]
    for row in summary["rows"]:
        rows.append([row["label"], _mean_std(row["AP_BEV"]), _mean_std(row["AP_3D"]),
                     clock(statistics.mean(row["wall_s"])),
                     clock(statistics.mean(row["cpu_s"]))])
    return rows


def format_table(summary: Mapping[str, Any]) -> str:
    """The setting's plain-text table with its caption and the shared source model's time."""
    rows = _cells(summary)
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = _caption(summary)
    for k, row in enumerate(rows):
        lines.append("  ".join(cell.ljust(w) if i == 0 else cell.rjust(w)
                               for i, (cell, w) in enumerate(zip(row, widths))))
        if k == 0:
            lines.append("  ".join("-" * w for w in widths))
    lines.append(f"source model (shared by every row): "
                 f"{clock(statistics.mean(summary['source_wall_s']))}; all steps: "
                 f"{clock(statistics.mean(summary['total_wall_s']))} per seed")
    return "\n".join(lines) + "\n"


def format_markdown(summary: Mapping[str, Any], image: Optional[str]) -> str:
    caption = _caption(summary)
    rows = _cells(summary)
    lines = [f"### {caption[0]}", "", "; ".join(caption[1:]) + ".", "",
             "| " + " | ".join(rows[0]) + " |", "|---" + "|---:" * (len(rows[0]) - 1) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows[1:]]
    lines += ["", f"Source model (shared by every row): "
                  f"{clock(statistics.mean(summary['source_wall_s']))} per seed."]
    if image is not None:
        lines += ["", f"![{summary['setting']}]({image})"]
    return "\n".join(lines) + "\n"


def plot_setting(summary: Mapping[str, Any], path: Path) -> None:
    """Bars of AP_BEV and AP_3D per method, error bars = std over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows = summary["rows"]
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(1.4 * len(rows) + 2, 3.2))
    for k, (label, _) in enumerate(METRICS):
        values = np.array([row[label] for row in rows], dtype=float)
        err = values.std(axis=1, ddof=1) if values.shape[1] > 1 else None
        ax.bar(x + (k - 0.5) * 0.38, values.mean(axis=1), 0.38, yerr=err, capsize=3,
               label=label)
    ax.set_xticks(x, [row["label"] for row in rows], fontsize=8)
    ax.set_ylabel("AP R40 moderate (%)")
    ax.set_title(summary["title"], fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


# the paper's findings (Wei et al., ECCV 2022) as (left row, right row, scope, the finding). Scopes: every setting, the single-dataset (pseudo
# low-beam) ones, the cross-sensor one. The figures: PointPillars in the official repository's
# README; the paper has no LD + ST3D row for single-dataset targets.
CLAIMS = (("source_val", "direct", "all", "direct transfer loses much of the source model's AP "
           "(KITTI direct transfer: 65.91 AP_3D on 32 beams, 38.75 on 16*)"),
          ("ld", "direct", "all", "LD is far above direct transfer (KITTI 16*: 55.24 vs 38.75 "
                                  "AP_3D; Waymo -> nuScenes: 19.12 vs 12.1)"),
          ("direct", "st3d", "single", "ST3D alone is below direct transfer on single-dataset "
                                       "targets (KITTI 16*: 37.02 vs 38.75 AP_3D)"),
          ("st3d", "direct", "cross", "ST3D alone is above direct transfer across datasets "
                                      "(Waymo -> nuScenes: 15.6 vs 12.1 AP_3D)"),
          ("ld_st3d", "ld", "cross", "LD + ST3D is above LD across datasets (Waymo -> "
                                     "nuScenes: 20.97 vs 19.12 AP_3D)"),
          # the ablations (st3d_plugin.run.ablation; Tables 4-6, KITTI 16*)
          ("ld", "oracle", "single", "LD is above density alignment alone, the labelled frames "
                                     "thinned the target's way and trained on (Table 4)"),
          ("ld", "ld_init", "all", "the mimic loss adds to density alignment and initialisation "
                                   "(KITTI 16*: 51.24 -> 55.24 AP_3D, Table 4)"),
          ("ld", "ld_single", "all", "progressive stages are above one 64-beam teacher "
                                     "(Table 6)"),
          ("ld_single", "ld_single_gt", "all", "mimicking in ROIs is above mimicking in gt "
                                               "boxes (Table 5)"),
          ("ld_single", "ld_single_all", "all", "mimicking in ROIs is above mimicking the whole "
                                                "map (Table 5)"))


def _verdict(per_seed: Mapping[str, Sequence[float]]) -> str:
    """Whether the gaps' signs agree with a finding. One seed: "yes" (both metrics positive),
    "no" (both negative) or "mixed". Several seeds (gaps paired by seed: each seed's rows share
    its source model), per metric "yes, every seed", "no, every seed", or "within the seed
    spread" when its gap changes sign from seed to seed; one answer when both metrics give it,
    else each metric's ("AP_BEV: yes, every seed; AP_3D: within the seed spread")."""
    words = {}
    for label, gaps in per_seed.items():
        seen = {gap > 0 for gap in gaps}
        if len(seen) > 1:
            words[label] = "within the seed spread"
        else:
            words[label] = ("yes" if seen == {True} else "no") + \
                (", every seed" if len(gaps) > 1 else "")
    answers = set(words.values())
    if len(answers) == 1:
        return answers.pop()
    if all(len(gaps) == 1 for gaps in per_seed.values()):
        return "mixed"
    return "; ".join(f"{label}: {word}" for label, word in words.items())


def check_claims(summaries: Sequence[Mapping[str, Any]]) -> List[Dict[str, Any]]:
    """Each claim of the paper against each setting that has both rows: the AP_BEV and AP_3D
    gaps (left - right) per seed, their mean and std, and the verdict of :func:`_verdict`. Both
    metrics are shown because at CPU-sized schedules AP_3D at IoU 0.7 is a few points at most,
    where one more box matched flips a sign."""
    out = []
    for left, right, scope, text in CLAIMS:
        for summary in summaries:
            kind = "single" if SETTINGS[summary["setting"]].mode is not None else "cross"
            rows = {row["method"]: row for row in summary["rows"]}
            if left not in rows or right not in rows or scope not in ("all", kind):
                continue
            per_seed = {label: [a - b for a, b in zip(rows[left][label], rows[right][label])]
                        for label, _ in METRICS}
            out.append({"claim": text, "setting": summary["setting"], "per_seed": per_seed,
                        "gaps": {label: statistics.mean(gaps) for label, gaps in per_seed.items()},
                        "spread": {label: statistics.stdev(gaps) if len(gaps) > 1 else None
                                   for label, gaps in per_seed.items()},
                        "agrees": _verdict(per_seed)})
    return out


def _gap(claim: Mapping[str, Any], label: str) -> str:
    spread = claim["spread"][label]
    return f"{claim['gaps'][label]:+.2f}" + ("" if spread is None else f" ± {spread:.2f}")


def format_claims(summaries: Sequence[Mapping[str, Any]]) -> str:
    labels = [label for label, _ in METRICS]
    lines = ["## Against the paper", "",
             "Gaps are left row minus right row, per seed on the same source model, then mean "
             "± std over the seeds.", "",
             "| paper's finding | setting | " + " | ".join(f"{label} gap (ours)" for label in labels)
             + " | agrees |", "|---|---|" + "---:|" * len(labels) + "---|"]
    for claim in check_claims(summaries):
        gaps = " | ".join(_gap(claim, label) for label in labels)
        lines.append(f"| {claim['claim']} | {claim['setting']} | {gaps} | {claim['agrees']} |")
    return "\n".join(lines) + "\n"


def write_report(report: Mapping[str, Any], docs_dir: Path, command: str) -> Path:
    """docs_dir/<preset>.md (one table per setting) and docs_dir/img/<preset>_<setting>.png."""
    parts = [f"# Benchmark: {report['description']}", "",
             "Written by `" + command + "`; every number below is a step's result.json in "
             "its output folder (a step finished earlier, by a piece of the run such as "
             "`--setting` / `--methods` or before a kill, is reused, not recomputed).", ""]
    for summary in report["settings"]:
        image = f"img/{report['preset']}_{summary['setting']}.png"
        plot_setting(summary, docs_dir / image)
        parts.append(format_markdown(summary, image))
    parts.append(format_claims(report["settings"]))
    path = docs_dir / f"{report['preset']}.md"
    atomic_write_text(path, "\n".join(parts))
    return path
