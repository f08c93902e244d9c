"""Computing a preset: for each setting and seed, its steps, each reused when its result is on
disk under its identity.

A step is computed in ``OUTPUT/steps/<step>-<identity>/``, its identity a digest of what it
computes from: the config sections it reads (``Step.reads``), fully resolved (bases merged, the
preset's SET and STEP_SET applied, paths to the data and checkpoints replaced by their roles),
its seed, the batch size, the simulated data's definition and the identities of the steps it
needs. The folder holds ``definition.json`` from the start and ``result.json``, written
atomically, once complete. A rerun reuses every step whose identity is unchanged (shared across
settings, seeds' tables and presets alike), re-runs exactly the steps whose inputs changed, each
in a new folder, and logs which and why (the keys that differ from the result linked before); a
step cut short resumes from its checkpoints (the trainers' own resume).
``OUTPUT/<preset>/<setting>/seed_<s>/<step>`` links to the folder the table used. Code changes
are not part of the identity: after an update that changes results, use another ``--output``.
"""
from __future__ import annotations

import json
import os
import resource
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, Mapping, Optional, Tuple

import torch

from st3d_plugin.distill.progressive import plan_from_config, resolve_ld_config
from st3d_plugin.engine.distributed import DistContext
from st3d_plugin.engine.options import TrainOptions
from st3d_plugin.config import naming_the_config
from st3d_plugin.errors import InputError
from st3d_plugin.fileio import PathLike, atomic_write_text
from st3d_plugin.identity import describe, differences, digest, plain
from st3d_plugin.run.data import Data, prepare_data
from st3d_plugin.run.presets import SETTINGS, RunPreset
from st3d_plugin.run.registry import get_step
from st3d_plugin.run.report import clock, format_table, setting_summary
from st3d_plugin.run.steps import config_file, step_config

RESULT = "result.json"
DEFINITION = "definition.json"  # written when a step starts: what its folder is computed from
STEPS_DIR = "steps"  # OUTPUT/steps/<step>-<identity>/: every preset's and setting's steps


@dataclass(frozen=True)
class RunContext:
    """What every setting run of one ``run_preset`` shares."""

    preset: RunPreset
    output: Path
    context: DistContext
    workers: int
    progress: bool
    announce: Callable[[str], None]


class SettingRun:
    """The steps of one setting and seed (the :class:`~st3d_plugin.run.registry.StepContext`
    its steps compute in)."""

    def __init__(self, run: RunContext, name: str, seed: int, data: Data) -> None:
        self.run = run
        self.name = name
        self.setting = SETTINGS[name]
        self.seed = seed
        self.data = data
        self.root = run.output / run.preset.name / name / f"seed_{seed}"
        self.results: Dict[str, Dict[str, Any]] = {}
        self._definitions: Dict[str, Dict[str, Any]] = {}

    # -- StepContext ---------------------------------------------------------------------------
    @property
    def preset(self) -> RunPreset:
        return self.run.preset

    @property
    def context(self) -> DistContext:
        return self.run.context

    def options(self) -> TrainOptions:
        """One checkpoint kept a training: a step hands on its last."""
        return TrainOptions(self.context, batch_size=self.preset.batch_size,
                            workers=self.run.workers, seed=self.seed, max_ckpt_save_num=1,
                            progress=self.run.progress)

    def stages(self) -> Tuple[Any, ...]:
        cfg = step_config(self.setting, "ld", self.data, self.preset)
        return plan_from_config(resolve_ld_config(cfg.LIDAR_DISTILL))[1]

    # -- identity ------------------------------------------------------------------------------
    def step_config(self, step: str, checkpoints: Mapping[str, str]) -> Any:
        """The config the step computes with, ``checkpoints`` giving the checkpoint of each
        step it needs (their paths, or placeholders when only the identity is wanted)."""
        return get_step(step).configure(self, step_config(self.setting, step, self.data,
                                                          self.preset), checkpoints)

    def definition(self, step: str) -> Dict[str, Any]:
        """What the step computes from, with data and checkpoints as identities, not paths
        (built once per step: it loads and resolves the step's config)."""
        if step not in self._definitions:
            self._definitions[step] = self._define(step)
        return self._definitions[step]

    def _define(self, step: str) -> Dict[str, Any]:
        spec = get_step(step)
        cfg = plain(self.step_config(step, {need: f"<{need} checkpoint>" for need in spec.needs}))
        roots = {str(self.data.source_root): "<source data>",
                 str(self.data.target_root): "<target data>"}
        sections = {key: _replace_strings(cfg[key], roots) for key in spec.reads if key in cfg}
        return {"step": step, "seed": self.seed, "batch_size": self.preset.batch_size,
                "data": self.data.identity, "config": sections,
                "needs": {need: self.identity(need) for need in spec.needs}}

    def identity(self, step: str) -> str:
        return digest(self.definition(step))

    def folder(self, step: str) -> Path:
        return self.run.output / STEPS_DIR / f"{step}-{self.identity(step)[:16]}"

    def _why(self, step: str, definition: Mapping[str, Any]) -> str:
        """Why the step is computed: new, or how it differs from the result linked before."""
        link = self.root / step
        previous = link / DEFINITION if link.is_symlink() else None
        if previous is None or not previous.is_file():
            return "no earlier result"
        try:
            old = json.loads(previous.read_text())
        except json.JSONDecodeError:
            return f"the earlier definition {previous} is unreadable"
        return "changed since the earlier result: " + describe(differences(old, definition))

    # -- computing -----------------------------------------------------------------------------
    def get(self, step: str) -> Dict[str, Any]:
        """The step's result, computed (after what it needs) unless already on disk."""
        if step in self.results:
            return self.results[step]
        spec = get_step(step)
        for need in spec.needs:
            self.get(need)
        out_dir, definition = self.folder(step), self.definition(step)
        path = out_dir / RESULT
        label = f"{self.name} seed {self.seed}: {spec.label}"
        _claim_definition(out_dir, definition)  # the folder's one record of its inputs
        if path.is_file():
            stored = json.loads(path.read_text())
            self.run.announce(f"== {label}: done earlier ({clock(stored['wall_s'])}), reused "
                              f"({out_dir})")
        else:
            self.run.announce(f"== {label}: {spec.describe(self)} (estimated "
                              f"~{clock(spec.estimate(self))} on 2 free cores) in {out_dir}: "
                              f"{self._why(step, definition)}")
            start, cpu = time.monotonic(), _cpu_s()
            checkpoints = {need: self.results[need]["checkpoint"] for need in spec.needs}
            cfg = self.step_config(step, checkpoints)
            with naming_the_config(config_file(self.setting, step), cfg,
                                   "with the run preset's SET and STEP_SET"):
                stored = dict(spec.compute(self, cfg, out_dir, checkpoints))
            stored["wall_s"] = round(time.monotonic() - start, 1)
            stored["cpu_s"] = round(_cpu_s() - cpu, 1)
            if "checkpoint" in stored:  # stored relative to OUTPUT: found from any folder
                stored["checkpoint"] = os.path.relpath(stored["checkpoint"], self.run.output)
            atomic_write_text(path, json.dumps(stored, indent=2, sort_keys=True) + "\n")
        _link(self.root / step, out_dir)
        if "checkpoint" in stored:
            stored = {**stored, "checkpoint": self._on_disk(stored["checkpoint"], out_dir)}
        self.results[step] = stored
        return stored

    def _on_disk(self, recorded: str, out_dir: Path) -> str:
        """A result's checkpoint: relative to OUTPUT. Results written before that was so hold
        it relative to the folder their run started in, unknown now; the checkpoint is then
        found inside the step's own folder ``out_dir`` (the recorded path names it), or from
        the folder this run started in."""
        path = Path(recorded)
        if path.is_absolute():
            return recorded
        under_output = self.run.output / path
        if under_output.exists():
            return str(under_output)
        if out_dir.name in path.parts[:-1]:
            inside = out_dir.joinpath(*path.parts[path.parts.index(out_dir.name) + 1:])
            if inside.exists():
                return str(inside)
        return str(path if path.exists() else under_output)


def _replace_strings(node: Any, table: Mapping[str, str]) -> Any:
    """``node`` with every string found in ``table`` replaced (paths -> their role)."""
    if isinstance(node, dict):
        return {key: _replace_strings(value, table) for key, value in node.items()}
    if isinstance(node, list):
        return [_replace_strings(value, table) for value in node]
    return table.get(node, node) if isinstance(node, str) else node


def _claim_definition(out_dir: Path, definition: Mapping[str, Any]) -> None:
    """The step folder's definition, written before anything else in it and checked on every
    later visit; a folder that holds another one (a digest prefix collision, or a hand edit) is
    refused, not mixed or reused."""
    path = out_dir / DEFINITION
    if path.is_file():
        try:
            stored = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise InputError(f"{path}: unreadable ({exc}); delete {out_dir}") from exc
        if stored != plain(definition):
            raise InputError(f"{path}: {out_dir} was started for another definition "
                             f"({describe(differences(stored, definition))}); delete it")
        return
    atomic_write_text(path, json.dumps(definition, indent=2, sort_keys=True) + "\n")


def _link(link: Path, target: Path) -> None:
    """``link`` -> ``target`` (relative), replaced atomically: where the table's step lives."""
    link.parent.mkdir(parents=True, exist_ok=True)
    relative = os.path.relpath(target, link.parent)
    if link.is_symlink() and os.readlink(link) == relative:
        return
    tmp = link.with_name(f".{link.name}.tmp-link")
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()
    os.symlink(relative, tmp)
    os.replace(tmp, link)


def _cpu_s() -> float:
    """CPU seconds of this process and its finished children (data-loader workers): on a
    shared machine, CPU time / wall time says how much of the cores a step really had."""
    own, children = (resource.getrusage(who) for who in (resource.RUSAGE_SELF,
                                                          resource.RUSAGE_CHILDREN))
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def run_preset(preset: RunPreset, output: Path, data_dir: Optional[PathLike] = None,
               workers: int = 2, progress: bool = True,
               announce: Callable[[str], None] = print) -> Dict[str, Any]:
    """Every setting, seed and method of ``preset``; prints and returns the tables
    (also written to OUTPUT/<preset>/summary.{json,txt})."""
    device = torch.device("cuda", 0) if torch.cuda.is_available() else torch.device("cpu")
    run = RunContext(preset, Path(output), DistContext(0, 1, device), workers, progress,
                     announce)
    summaries = []
    for name in preset.settings:
        setting = SETTINGS[name]
        announce(f"== {name}: simulated data ({setting.sim_preset}, {preset.sim_size}), "
                 "made once and reused")
        data = prepare_data(setting, preset, data_dir, max(workers, 1), progress)
        runs = []
        for seed in preset.seeds:
            setting_run = SettingRun(run, name, seed, data)
            for method in preset.methods:
                setting_run.get(method)
            runs.append(setting_run)
        summaries.append(setting_summary(name, preset, runs))
    report = {"preset": preset.name, "description": preset.description, "settings": summaries}
    text = "\n".join(format_table(s) for s in summaries)
    root = run.output / preset.name
    atomic_write_text(root / "summary.json", json.dumps(report, indent=2) + "\n")
    atomic_write_text(root / "summary.txt", text)
    announce("\n" + text)
    return report
