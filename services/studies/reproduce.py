"""`slr reproduce`: the whole paper in one run — data, both steering CNNs, Grad-CAM, label
removal, camouflage, the remapping picture (Fig. 5), Table II with the closed loop — written as
report.md (every figure and table, and where we agree with the paper or not) and results.json."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from services.core.datasets import Dataset
from services.core.labels import PAPER, RemappingTable
from services.core.progress import Progress, quiet
from services.models.cache import TrainingCost
from services.studies import tables
from services.studies.comparisons import comparison_jobs, run_comparison
from services.studies.data import Caches, preset_data, simulating_beside
from services.studies.dead import DEAD_MODEL, dead_line
from services.studies.fidelity import fidelity
from services.studies.figures import remapping_figure
from services.studies.requests import (
    ComparisonRequest,
    ReproductionRequest,
    SearchRequest,
    StudyRequest,
)
from services.studies.results import (
    OTHER_PAINT,
    ComparisonResult,
    LabelRemovalResult,
    RemovalRow,
    Reproduction,
    StudyResult,
)
from services.studies.search import run_search
from services.studies.studies import run_study, study_jobs
from services.studies.tables import interval

PAPER_TOP = ["Sidewalks", "RoadLines", "Roads", "Fences"]  # Fig. 4's most important labels
PAPER_TABLE2 = {"all_labels": (5.68, 9.59, 9.15), "remapped": (4.64, 9.20, 9.11)}  # 1e-3


def remap_figure(data: Path, path: Path, table: RemappingTable = PAPER, samples: int = 3) -> None:
    """Fig. 5 from a dataset's frames."""
    with Dataset(data) as ds:
        picks = np.linspace(0, len(ds) - 1, samples).astype(int)
        rows = [ds.row(int(i)) for i in picks]
    remapping_figure([(r["rgb"], r["semantic"]) for r in rows], table, path)


def reproduce(
    request: ReproductionRequest,
    out: Path,
    caches: Caches,
    progress: Progress = quiet,
    on_plan: Callable[[TrainingCost], None] = lambda cost: None,
) -> Reproduction:
    """The request's part over the preset's seeds: the paper's studies and Table II, what goes
    beyond it, or both. All models train first, in one pool of worker processes (the cores
    stay busy across studies); each study then takes its models from the cache. `on_plan`
    hears what that costs before any of it trains."""
    preset, seed, seeds = request.preset, request.seed, request.seeds
    paper_part, beyond_part = request.part in ("paper", "all"), request.part in ("beyond", "all")
    with caches.models.kept_workers():  # one pool for every round of training
        out.mkdir(parents=True, exist_ok=True)
        timings: dict[str, float] = {}
        started = time.monotonic()

        def timed(name: str, lo: float, hi: float, work):
            t = time.monotonic()
            value = work(lambda p, message: progress(lo + (hi - lo) * p, f"{name}: {message}"))
            timings[name] = time.monotonic() - t
            return value

        data_other = None
        with contextlib.ExitStack() as beside:
            if paper_part:  # the other paint's data in a process of its own meanwhile
                beside.enter_context(simulating_beside(preset, seed, caches, OTHER_PAINT))
            data = timed("data", 0.0, 0.03, lambda p: preset_data(preset, seed, caches, p))
            if paper_part:
                data_other = timed(
                    f"data_{OTHER_PAINT}",
                    0.03,
                    0.06,
                    lambda p: preset_data(preset, seed, caches, p, paint=OTHER_PAINT),
                )
        removal = StudyRequest(kind="label_removal", preset=preset, seed=seed, seeds=seeds)
        gradcam = StudyRequest(kind="gradcam", preset=preset, seed=seed, seeds=seeds)
        retrain = StudyRequest(kind="retrain", preset=preset, seed=seed, seeds=seeds)
        comparison = ComparisonRequest(
            remapping=PAPER.name,
            preset=preset,
            seed=seed,
            seeds=seeds,
            loss_weights="importance" if beyond_part else "uniform",
        )
        # the longest trainings first, so the pool does not end on one of them alone
        jobs = [job for _, _, job in comparison_jobs(comparison, PAPER, data)]
        if beyond_part:  # its all-label models are label removal's
            jobs += study_jobs(retrain, data)
        if paper_part:
            jobs += study_jobs(removal, data) + study_jobs(removal, data_other)
            jobs += study_jobs(gradcam, data)
        cache = caches.models
        cost = cache.cost(jobs)
        on_plan(cost)
        progress(0.06, f"models: {cost.describe()}")
        trained = timed("models", 0.06, 0.6, lambda p: cache.ensure(jobs, p))
        studies: dict[str, StudyResult] = {}
        runs = []
        if paper_part:
            runs += [
                ("label_removal", removal, data, 0.6),
                (
                    "camouflage",
                    removal.model_copy(update={"perturbation": "camouflage"}),
                    data,
                    0.61,
                ),
                ("gradcam", gradcam, data, 0.62),
                (f"label_removal_{OTHER_PAINT}", removal, data_other, 0.63),
            ]
        if beyond_part:
            runs += [("retrain", retrain, data, 0.64)]
        for name, study, dataset, lo in runs:
            studies[name] = timed(
                name,
                lo,
                lo + 0.01,
                lambda p, r=study, d=dataset, n=name: run_study(r, d, out / n, p, caches),
            )
        paint_fidelity = None
        if paper_part:
            paint_fidelity = fidelity(data_other, data, out / "paint_fidelity")
            remap_figure(data, out / "fig5_remapping.png")
        table2 = timed(
            "table2",
            0.65,
            0.75,
            lambda p: run_comparison(comparison, PAPER, data, out / "table2", p, caches),
        )
        searched = None
        if beyond_part:
            search = SearchRequest(preset=preset, seed=seed, seeds=seeds)
            searched = timed(
                "search", 0.75, 1.0, lambda p: run_search(search, data, out / "search", p, caches)
            )
        timings["total"] = time.monotonic() - started
        with Dataset(data) as ds:
            info = ds.info()
        results = Reproduction(
            preset=preset,
            part=request.part,
            seed=seed,
            seeds=removal.training_seeds(),
            models_trained=trained,
            models_cached=cost.cached,
            label_removal=studies.get("label_removal"),
            camouflage=studies.get("camouflage"),
            gradcam=studies.get("gradcam"),
            label_removal_other_paint=studies.get(f"label_removal_{OTHER_PAINT}"),
            retrain=studies.get("retrain"),
            paint_fidelity=paint_fidelity,
            table2=table2,
            search=searched,
            timings_s=timings,
            data=info,
        )
        (out / "results.json").write_text(results.model_dump_json(indent=2))
        (out / "report.md").write_text(report(results))
        return results


AGREEMENT_RULE = (
    "a paper label agrees where it counts as important here (its 95% interval of the MSE "
    "increase lies above zero) and its 95% rank range reaches the top four"
)


def paragraph(line: str | None) -> list[str]:
    """A line and the blank line after it, or nothing."""
    return [line, ""] if line else []


def increase_table(rows: list[RemovalRow]) -> list[str]:
    increases, intervals = [r.increase for r in rows], [r.increase_ci for r in rows]
    return tables.ranking(rows, "increase", increases, intervals, ".2e").markdown()


def paper_agreement(removal: LabelRemovalResult) -> tuple[list[str], str]:
    """Each of the paper's top four, label by label, and the verdict by AGREEMENT_RULE."""
    by_label = {row.label: row for row in removal.labels}
    lines = [
        "| paper's rank | label | our rank (95% range) | increase, 95% interval | agrees |",
        "|---|---|---|---|---|",
    ]
    agreeing = []
    for k, label in enumerate(PAPER_TOP, 1):
        row = by_label[label]
        agrees = row.important and row.rank_range[0] <= len(PAPER_TOP)
        agreeing += [label] if agrees else []
        lo, hi = row.rank_range
        lines.append(
            f"| {k} | {label} | {row.rank} ({lo}-{hi}) | {interval(row.increase_ci)} | "
            f"{'yes' if agrees else 'no'} |"
        )
    if len(agreeing) == len(PAPER_TOP):
        verdict = "All four of the paper's most important labels agree: this agrees with the paper."
    else:
        verdict = (
            f"{len(agreeing)} of the paper's four agree ({', '.join(agreeing) or 'none'}): "
            "this does not fully agree with the paper."
        )
    return lines, verdict


def paint_section(r: Reproduction) -> str:
    """Label removal's ranking under the default paint beside the same run under the other."""
    other = {x.label: x for x in r.label_removal_other_paint.labels}
    paint = r.paint_fidelity["datasets"]
    lines = [
        f"The same recipe and seeds with CARLA 0.9.5+'s paint (one broken centre line): "
        f"RoadLines are {paint[0]['share']['RoadLines']:.2%} of pixels there against "
        f"{paint[1]['share']['RoadLines']:.2%} under {r.data['paint']} "
        f"([fidelity](paint_fidelity/fidelity.md)).",
        "",
        f"| label | rank, {r.data['paint']} | increase | rank, {OTHER_PAINT} | increase |",
        "|---|---|---|---|---|",
    ]
    for row in r.label_removal.labels:
        there = other[row.label]
        lines.append(
            f"| {row.label} | {row.rank} ({row.rank_range[0]}-{row.rank_range[1]}) "
            f"| {row.increase:+.2e} | {there.rank} "
            f"({there.rank_range[0]}-{there.rank_range[1]}) | {there.increase:+.2e} |"
        )
    return "\n".join(lines)


def table2_section(t: ComparisonResult) -> list[str]:
    rows = {row.model: row for row in t.rows}

    def mse_row(name: str) -> str:
        row = rows[name]

        def cell(value: float | None, std: float | None) -> str:
            if value is None:
                return "-"
            return f"{value * 1e3:.2f}" + (f" ± {std * 1e3:.2f}" if std is not None else "")

        mse = " / ".join(
            cell(value, std)
            for value, std in (
                (row.train_mse, row.train_mse_std),
                (row.val_mse, row.val_mse_std),
                (row.test_mse, row.test_mse_std),
            )
        )
        theirs = " / ".join(f"{v:.2f}" for v in PAPER_TABLE2[name]) if name in PAPER_TABLE2 else "-"
        cl = row.closed_loop
        return (
            f"| {name} | {mse} | {theirs} | {row.miou:.2f} | {cl.time_in_lane:.0%} | "
            f"{cl.rms_lateral_m:.2f} | {cl.lane_departures:.1f} |"
        )

    lines = [
        f"Control MSE in 1e-3 (train / val / test, mean ± std over {len(t.seeds)} seeds), "
        "ours beside the paper's; perception mIoU; closed loop on Town02 (test weather).",
        "",
        "| model | ours | paper | mIoU | in lane | RMS lateral m | departures |",
        "|---|---|---|---|---|---|---|",
        *(mse_row(name) for name in rows),
        "",
        "![table 2](table2/figure.png)",
        "",
        "Remapped minus all labels, paired by seed (the MSEs also by frame), with 95% bootstrap "
        'intervals. The verdict is "no measurable degradation" only where the interval '
        "includes zero and its worse end lies within the tolerance: 10% of the all-labels value "
        "for an MSE, 5 points of time in lane, 0.1 m of RMS lateral error, 1 lane departure or "
        "off-road event per drive.",
        "",
        "| metric | all labels | difference | 95% interval | verdict |",
        "|---|---|---|---|---|",
    ]
    for d in t.differences:
        lines.append(
            f"| {d.metric} | {d.all_labels:.3g} | {d.difference:+.3g} | "
            f"{interval(d.ci, '.3g')} | {d.verdict} |"
        )
    return lines


def beyond_section(r: Reproduction) -> list[str]:
    """Remove and retrain beside label removal, the smallest label set, and perception
    trained with importance-weighted loss."""
    retrain = r.retrain
    agreement = retrain.rank_agreement
    lines = [
        "## Beyond the paper",
        "",
        "### Remove and retrain",
        "",
        "Each label folded into None and the semantic steering CNN trained again on the same "
        "seeds (Hooker et al., NeurIPS 2019): the test-MSE increase over the all-label model "
        "is what the policy needs the label for; label removal's rank (a channel zeroed at test "
        "time, an input the model never saw) is how sensitive the all-label model is to it. "
        f"Kendall's tau between the two rankings: {agreement.kendall_tau:.2f}; where they "
        f"disagree ({agreement.rule}): {', '.join(agreement.disagree) or 'nowhere'}.",
        "",
        *tables.retrain_ranking(retrain.labels, "+.2e", ".2e", folded_into=False).markdown(),
    ]
    if any(row.dead_seeds for row in retrain.labels):
        lines += ["", f"dead: {DEAD_MODEL}."]
    search = r.search
    lines += [
        "",
        "![remove and retrain against label removal](retrain/figure.png)",
        "",
        "### The smallest label set that still drives",
        "",
        f"Greedy merges from 13 classes down to 2: at each step every merge of one class into "
        f"another is ranked by what label removal predicts for it, the {search.top_k} most "
        "promising are retrained, and the one with the lowest validation MSE is kept. Test MSE "
        "with 95% intervals; the difference from all labels is paired by seed and frame. "
        f"{search.rule}: **{search.chosen} classes**.",
        "",
        *tables.search_steps(search, ".2e", ".2e").markdown(),
    ]
    scored, merges = [*search.steps, search.paper], search.steps[1:]
    chosen = search.chosen_step()
    timed = [s for s in merges if s.ranking_s is not None]  # a record may predate step timing
    ranking = sum(s.ranking_s or 0.0 for s in timed) / 60
    training = sum(s.training_s or 0.0 for s in timed) / 60
    lines += [
        *(["", f"dead: {DEAD_MODEL}."] if any(s.dead_seeds for s in scored) else []),
        "",
        f"{'Its' if len(timed) == len(merges) else f'{len(timed)} of its {len(merges)}'} steps "
        f"took {ranking + training:.0f} min of wall time in the runs that made them "
        f"({ranking:.0f} min ranking merges, {training:.0f} min training and scoring them; a "
        "resumed search counts each step once).",
        "",
        f"The chosen table's classes: {', '.join(chosen.targets)} (every step's full table "
        "is in results.json, `search.steps[i].mapping`, ready for `PUT /remappings/{name}`).",
        "",
        "![search](search/figure.png)",
        "",
        "Closed loop on Town02, test weather, perception and control trained on each table:",
        "",
        *tables.closed_loop(search.closed_loop or []).markdown(),
    ]
    table2 = r.table2
    if table2.importance_weighting is None or table2.differences_importance is None:
        raise ValueError("the reproduction's Table II was run without importance weighting")
    weights = table2.importance_weighting.weights
    rows = {row.model: row for row in table2.rows}
    classes = list(weights)
    lines += [
        "",
        "### Importance-weighted perception",
        "",
        "The remapped perception trained again with a cross-entropy weight per class from label "
        f"removal's importance on the validation split ({table2.importance_weighting.rule}); "
        "its control MSE and closed loop are Table II's third row above. Per-class IoU:",
        "",
        "| model | " + " | ".join(classes) + " |",
        "|---|" + "---|" * len(classes),
        "| loss weight | " + " | ".join(f"{weights[c]:.2f}" for c in classes) + " |",
        *(
            f"| {name} | "
            + " | ".join(
                "-" if (iou := rows[name].iou.get(c)) is None else f"{iou:.2f}" for c in classes
            )
            + " |"
            for name in ("remapped", "remapped_importance")
        ),
        "",
        "Importance-weighted minus uniformly weighted remapped perception, paired by seed:",
        "",
        "| metric | uniform | difference | 95% interval | verdict |",
        "|---|---|---|---|---|",
        *(
            f"| {d.metric} | {d.remapped:.3g} | {d.difference:+.3g} | "
            f"{interval(d.ci, '.3g')} | {d.verdict} |"
            for d in table2.differences_importance
        ),
    ]
    return lines


def report(r: Reproduction) -> str:
    studied = r.label_removal or r.retrain
    splits = r.data.get("splits", {})
    part = {"paper": "the paper's part", "beyond": "the part beyond the paper", "all": "all"}
    lines = [
        f"# slr reproduce — preset `{r.preset}`, seeds {', '.join(map(str, r.seeds))}, "
        f"{part[r.part]}",
        "",
        f"Data: {r.data['frames']} frames of the embedded simulator, CoRL2017 splits "
        f"({', '.join(f'{k} {v}' for k, v in splits.items())}); Town01 trains, Town02 tests. "
        f"Studies measure on the {studied.split if studied else 'test'} split. "
        f"{r.models_trained} models trained. "
        f"Took {r.timings_s['total']:.0f} s "
        f"({', '.join(f'{k} {v:.0f} s' for k, v in r.timings_s.items() if k != 'total')}).",
        "",
        tables.labelling_line(r.data.get("labelling")),
        "",
        "Every ranking is the mean over the training seeds, with a 95% interval from a "
        "bootstrap over evaluation frames and seeds (1,000 resamples) and each label's 95% "
        "rank range.",
        "",
        *(paper_sections(r) if r.label_removal is not None else []),
        "## Table II",
        "",
        *table2_section(r.table2),
        "",
        "Offline MSE and driving quality need not agree (Codevilla et al., ECCV 2018): both "
        "are reported.",
        "",
        *(beyond_section(r) if r.retrain is not None else []),
        "",
        "Caveats: the data is our embedded simulator, not CARLA; small presets train small "
        "models briefly, so rankings move with the seed: read the intervals.",
    ]
    return "\n".join(lines) + "\n"


def paper_sections(r: Reproduction) -> list[str]:
    """Fig. 4 under both paints, camouflage, Fig. 3 and Fig. 5."""
    removal, gradcam = r.label_removal, r.gradcam
    assert removal is not None and gradcam is not None and r.camouflage is not None
    assert r.label_removal_other_paint is not None
    agreement, verdict = paper_agreement(removal)
    empty = gradcam.empty_maps
    sanity = gradcam.sanity_check
    tau = removal.kendall_tau
    return [
        "## Label removal (Fig. 4)",
        "",
        f"Baseline steering MSE {removal.baseline_mse:.2e} "
        f"{interval(removal.baseline_mse_ci)}. Kendall's tau between the seeds' rankings: "
        + (f"{tau:.2f}." if tau is not None else "one seed."),
        "",
        *increase_table(removal.labels),
        "",
        "![label removal](label_removal/figure.png)",
        "",
        *paragraph(dead_line(removal.dead_seeds)),
        f"The paper finds {', '.join(PAPER_TOP)} most important. Rule: {AGREEMENT_RULE}.",
        "",
        *agreement,
        "",
        verdict,
        "",
        f"## Label removal under {OTHER_PAINT} paint",
        "",
        paint_section(r),
        "",
        f"![label removal, {OTHER_PAINT} paint](label_removal_{OTHER_PAINT}/figure.png)",
        "",
        *paragraph(dead_line(r.label_removal_other_paint.dead_seeds)),
        "## Camouflage",
        "",
        "Folding each label into its nearest look-alike instead of zeroing it:",
        "",
        *increase_table(r.camouflage.labels),
        "",
        "![camouflage](camouflage/figure.png)",
        "",
        "## Grad-CAM at layer 7 (Fig. 3)",
        "",
        "Labels ranked by their share of the |steer| heat (mean heat per pixel would put rare "
        "labels first: a label on 1% of the pixels with a little heat on each outranks the "
        "road). Important: the label's share of heat exceeds its share of pixels (95% interval "
        "of the difference above zero).",
        "",
        *tables.ranking(
            gradcam.labels,
            "share",
            [row.share for row in gradcam.labels],
            [row.share_ci for row in gradcam.labels],
            ".1%",
        ).markdown(),
        "",
        "![grad-cam shares](gradcam/bars.png)",
        "",
        *paragraph(dead_line(gradcam.dead_seeds)),
        f"Empty maps (no heat left after Grad-CAM's ReLU), over {empty.frames} frame-model "
        f"pairs: |steer| {empty.magnitude}, heat pushing right {empty.right}, heat "
        f"pushing left {empty.left}. Sanity check against the same network with randomised "
        f"weights: mean Spearman rank correlation {sanity.spearman:.2f} over "
        f"{sanity.frames} frames, {'passes' if sanity.passes else 'FAILS'} "
        f"({sanity.rule}); before the ReLU the correlation is "
        f"{sanity.spearman_before_relu:.2f}, and {sanity.empty_randomised} of the "
        "randomised network's maps are empty.",
        "",
        "The figure shows, per frame, the heat that pushes the steer right (the signed target's "
        "positive part) and left (its negative part): "
        + ", ".join(f"{p.why} (steer {p.steer:+.2f})" for p in gradcam.panels)
        + ".",
        "",
        "![grad-cam](gradcam/figure.png)",
        "",
        "## Remapping (Table I, Fig. 5)",
        "",
        "![remapping](fig5_remapping.png)",
        "",
    ]
