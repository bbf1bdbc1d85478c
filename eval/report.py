"""The evaluation report: runs the sections for a policy and assembles their output.

    from eval.report import build_report
    build_report(policy, Settings(quick=True), "reports/follower",
                 sections=("ct", "recall"), baselines=("random",))

writes into the output folder

    report.md      self-contained Markdown (tables, the figures beside it)
    report.html    the same as HTML (when markdown-it-py is installed)
    report.json    every number, the settings, the seeds, timings
    figures/*.png  the sections' figures; baselines/<name>/figures/*.png theirs
    recordings/*.mcap  a few episodes per section (goalcycle_suite.recording)

Sections are the modules `eval.<name>` of SECTIONS: SECTION_MODULES maps each name to
a function that imports its module (`from eval import ct`), called when the section runs,
so a report imports only the sections it runs, and an import error is raised, never
skipped. A section module provides `run(policy, settings, out_dir) ->
SectionResult` and, optionally, `compare(results_by_label, out_dir) -> (markdown,
figures)` for the table beside the reference policies (without it the report compares
`numbers["summary"]`, when the section gives one). `section_options[name]` are keyword
arguments of that section's `run` (e.g. eval memory's `config`), the same for the policy
and its baselines, so that they play the same worlds.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
import subprocess
import sys
import time
from types import ModuleType
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from goalcycle_suite import seeds

from eval.common import REFERENCE_POLICIES, PolicySpec, SectionResult, Settings



# Each section's module, imported when the section runs (the sections pull in JAX,
# matplotlib and the agent; a report imports only those it runs).
def _ct():
    from eval import ct
    return ct


def _recall():
    from eval import recall
    return recall


def _generalisation():
    from eval import generalisation
    return generalisation


def _fidelity():
    from eval import fidelity
    return fidelity


def _neural():
    from eval import neural
    return neural


def _relocation():
    from eval import relocation
    return relocation


def _selectivity():
    from eval import selectivity
    return selectivity


def _memory():
    from eval import memory
    return memory


SECTION_MODULES: dict[str, Callable[[], ModuleType]] = {
    "ct": _ct, "recall": _recall, "generalisation": _generalisation, "fidelity": _fidelity,
    "neural": _neural, "relocation": _relocation, "selectivity": _selectivity,
    "memory": _memory,
}
SECTIONS = tuple(SECTION_MODULES)
REFERENCE_LABELS = {"random": "random", "oracle": "solo oracle", "follower": "follower",
                    "remember": "follow-and-remember", "path": "path replayer"}


def load_section(name: str) -> ModuleType:
    """The section's module (imported now, through SECTION_MODULES)."""
    if name not in SECTION_MODULES:
        raise ValueError(f"section {name!r} is not one of {tuple(SECTION_MODULES)}")
    return SECTION_MODULES[name]()


def reference_spec(name: str) -> PolicySpec:
    if name not in REFERENCE_POLICIES:
        raise ValueError(f"baseline {name!r} is not one of {REFERENCE_POLICIES}")
    return PolicySpec("reference", name, REFERENCE_LABELS[name])


def jsonable(value: Any) -> Any:
    """Plain JSON: NaN and infinities become null, numpy scalars and arrays Python values."""
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return jsonable(dataclasses.asdict(value))
    return value


def _git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=5, cwd=os.path.dirname(os.path.abspath(__file__)))
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def _summary_table(results: Mapping[str, SectionResult]) -> str | None:
    """The generic comparison: every section's `numbers["summary"]` side by side."""
    if not all(isinstance(r.numbers.get("summary"), Mapping) for r in results.values()):
        return None
    labels = list(results)
    keys = list(dict.fromkeys(k for r in results.values() for k in r.numbers["summary"]))
    lines = ["| | " + " | ".join(labels) + " |", "|---|" + "---:|" * len(labels)]
    for key in keys:
        cells = []
        for label in labels:
            value = results[label].numbers["summary"].get(key)
            ok = isinstance(value, (int, float)) and math.isfinite(value)
            cells.append(f"{value:.3g}" if ok else "–")
        lines.append(f"| {key} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _relocate(result: SectionResult, prefix: str) -> SectionResult:
    """A baseline's result with its paths relative to the report folder."""
    return dataclasses.replace(result, figures=[os.path.join(prefix, f) for f in result.figures],
                               recordings=[os.path.join(prefix, r) for r in result.recordings])


def seeds_text(settings: Settings) -> str:
    return (f"Every evaluation world that is not a probe comes from a held-out seed at or "
            f"above `seed_base` = {settings.seed_base} (each section adds its own offset; "
            f"the seeds it used are listed under it and in report.json as "
            f"`sections.<name>.numbers.seeds`). They lie below the probes' reserved range "
            f"[{seeds.PROBE_SEED_MIN}, {seeds.PROBE_SEED_MAX}]; the default base "
            f"{seeds.HELD_OUT_SEED_MIN} lies above every training world (training draws its "
            f"worlds below {seeds.TRAINING_SEED_LIMIT}; goalcycle_suite.seeds holds the "
            f"ranges), so no evaluation world is a training world. Probe worlds use their "
            f"reserved probe seeds, which training never draws "
            f"(goalcycle_suite.seeds.check_training_seed).")


def build_report(policy: PolicySpec, settings: Settings, out_dir: str,
                 sections: Sequence[str] = SECTIONS, baselines: Sequence[str] = (),
                 log=None, section_options: Mapping[str, Mapping[str, Any]] | None = None
                 ) -> dict[str, Any]:
    """Runs `sections` for `policy` (and the reference `baselines` beside it); writes the
    report files into `out_dir`; returns what report.json holds. section_options: keyword
    arguments of each named section's `run`."""
    sections = list(sections)
    for name in sections:
        if name not in SECTION_MODULES:
            raise ValueError(f"section {name!r} is not one of {tuple(SECTION_MODULES)}")
    if len(set(sections)) != len(sections):
        raise ValueError(f"sections {sections} name a section twice")
    baseline_specs = [reference_spec(b) for b in baselines]
    if len(set(baselines)) != len(baselines):
        raise ValueError(f"baselines {list(baselines)} name a policy twice")
    if policy.kind == "reference" and policy.source in baselines:
        raise ValueError(f"baseline {policy.source!r} is the policy under test")
    section_options = dict(section_options or {})
    unknown = sorted(set(section_options) - set(SECTION_MODULES))
    if unknown:
        raise ValueError(f"section_options name {unknown}, not among {tuple(SECTION_MODULES)}")
    log = log or (lambda text: print(text, file=sys.stderr, flush=True))
    os.makedirs(out_dir, exist_ok=True)
    started = time.time()
    entries: list[dict[str, Any]] = []
    for name in sections:
        module = load_section(name)
        log(f"[eval] section {name}: {policy.label}")
        start = time.perf_counter()
        options = dict(section_options.get(name, {}))
        result = module.run(policy, settings, out_dir, **options)
        if not isinstance(result, SectionResult):
            raise TypeError(f"eval.{name}.run returned {type(result).__name__}, not SectionResult")
        entry = {"name": name, "result": result, "seconds": time.perf_counter() - start,
                 "baselines": {}, "comparison": None}
        for spec in baseline_specs:
            log(f"[eval] section {name}: baseline {spec.label}")
            prefix = os.path.join("baselines", spec.source)
            start = time.perf_counter()
            other = module.run(spec, dataclasses.replace(settings, recordings_per_section=0),
                               os.path.join(out_dir, prefix), **options)
            entry["baselines"][spec.label] = (_relocate(other, prefix),
                                              time.perf_counter() - start)
        if baseline_specs:
            results = {policy.label: result, **{l: r for l, (r, _) in entry["baselines"].items()}}
            if hasattr(module, "compare"):
                entry["comparison"] = module.compare(results, out_dir)
            else:
                table = _summary_table(results)
                entry["comparison"] = (table or "The section gives no summary numbers to "
                                       "compare; see each policy's numbers in report.json.", [])
        entries.append(entry)
    report = _report_json(policy, settings, sections, baselines, entries, started)
    with open(os.path.join(out_dir, "report.json"), "w") as f:
        json.dump(jsonable(report), f, indent=1, allow_nan=False)
    markdown = _markdown(policy, settings, baseline_specs, entries, report)
    with open(os.path.join(out_dir, "report.md"), "w") as f:
        f.write(markdown)
    html = _html(markdown, f"Evaluation report: {policy.label}")
    if html is not None:
        with open(os.path.join(out_dir, "report.html"), "w") as f:
            f.write(html)
    report["files"] = {"markdown": "report.md", "json": "report.json",
                       "html": "report.html" if html is not None else None}
    return report


def _report_json(policy, settings, sections, baselines, entries, started) -> dict:
    return {
        "policy": dataclasses.asdict(policy),
        "settings": dataclasses.asdict(settings),
        "sections_requested": list(sections),
        "baselines": list(baselines),
        "held_out_seeds": {"seed_base": settings.seed_base,
                           "probe_seed_range": [seeds.PROBE_SEED_MIN, seeds.PROBE_SEED_MAX],
                           "by_section": {e["name"]: e["result"].numbers.get("seeds")
                                          for e in entries},
                           "probe_seeds_by_section": {e["name"]: e["result"].numbers.get("probe_seeds")
                                                      for e in entries}},
        "sections": {e["name"]: {
            "title": e["result"].title, "seconds": e["seconds"],
            "numbers": e["result"].numbers, "figures": e["result"].figures,
            "recordings": e["result"].recordings,
            "baselines": {label: {"numbers": r.numbers, "figures": r.figures, "seconds": s}
                          for label, (r, s) in e["baselines"].items()},
            "comparison_figures": e["comparison"][1] if e["comparison"] else []}
            for e in entries},
        "git_commit": _git_commit(),
        "created": datetime.datetime.fromtimestamp(started).isoformat(timespec="seconds"),
        "seconds": time.time() - started,
    }


def _markdown(policy, settings, baseline_specs, entries, report) -> str:
    kind = "agent checkpoint" if policy.kind == "checkpoint" else "reference policy"
    lines = [f"# Evaluation report: {policy.label}", "",
             f"- Policy: {kind} `{policy.source}`",
             *([("- Acting: the policy's mean action in every section, but for the memory "
                 "section, which reports sampled actions (as in training) beside it")]
               if policy.kind == "checkpoint" else []),
             f"- Size: {'quick (smoke size)' if settings.quick else 'full'}; "
             f"{settings.trial_steps}-step trials; {settings.workers} worker process(es)",
             f"- Reference policies beside it: "
             f"{', '.join(s.label for s in baseline_specs) or 'none'}",
             f"- Created {report['created']}"
             + (f" at commit `{report['git_commit']}`" if report["git_commit"] else "")
             + f"; {report['seconds']:.0f} s", "",
             "Every number below is in report.json; figures are in figures/, recordings "
             "(MCAP, open with Foxglove or `goalcycle_suite.recording.read_trajectory`) in "
             "recordings/.", "", "## Held-out seeds", "", seeds_text(settings), "",
             "## Contents", ""]
    for k, e in enumerate(entries, start=1):
        lines.append(f"{k}. {e['result'].title} (`{e['name']}`, {e['seconds']:.0f} s)")
    for k, e in enumerate(entries, start=1):
        result = e["result"]
        lines += ["", f"## {k}. {result.title}", "", result.markdown.strip(), ""]
        if result.recordings:
            lines.append("Recordings: " + ", ".join(f"[{os.path.basename(r)}]({r})"
                                                    for r in result.recordings))
        if e["comparison"] is not None:
            text, _ = e["comparison"]
            lines += ["", f"### {result.title}: beside the reference policies", "", text.strip()]
            for label, (other, _) in e["baselines"].items():
                if other.figures:
                    lines.append("")
                    lines.append(f"{label}'s own figures: " + ", ".join(
                        f"[{os.path.basename(f)}]({f})" for f in other.figures))
    return "\n".join(lines) + "\n"


def _html(markdown: str, title: str) -> str | None:
    try:
        from markdown_it import MarkdownIt
    except ImportError:
        return None
    body = MarkdownIt("commonmark").enable("table").render(markdown)
    style = ("body{font-family:sans-serif;max-width:72em;margin:2em auto;padding:0 1em}"
             "table{border-collapse:collapse;margin:1em 0}"
             "td,th{border:1px solid #bbb;padding:2px 8px}img{max-width:100%}")
    import html
    return (f"<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>{html.escape(title)}</title>"
            f"<style>{style}</style></head><body>\n{body}</body></html>\n")
