"""The evaluation suite's report: keyframes pooled per dataset, Table 1 and the per-scene, per-frame and settings
tables (markdown for reading, csv with every digit), the abs-rel plot, and the files of one setting
(:func:`write_setting_outputs`). :mod:`videomvs.suite` runs the suite and calls these."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

from videomvs.metrics import METRIC_NAMES, mean_metrics

if TYPE_CHECKING:
    from videomvs.suite import SceneResult, Setting

ALL_COLUMN = "all"
"""Column of the keyframes of all datasets pooled together (written when there is more than one dataset)."""


def pooled(results: Sequence[SceneResult]) -> tuple[dict[str, float], int]:
    """Mean of each metric over all scored keyframes of ``results`` (each keyframe weighs the same).

    Returns:
        ``(means, n_scored)``.
    """
    frames = [f for r in results for f in r.per_frame]
    return mean_metrics(frames), sum(r.n_scored for r in results)


# ----------------------------------------------------------------------------------------------------------------
# tables and plots


def _fmt(value: float, digits: int = 4) -> str:
    return "nan" if value is None or math.isnan(value) else f"{value:.{digits}f}"


def _exact(value: float) -> str:
    return "nan" if math.isnan(value) else repr(float(value))


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A GitHub-markdown table (first column left-aligned, the others right-aligned)."""
    align = [":---"] + ["---:"] * (len(header) - 1)
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join(align) + " |"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def csv_text(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """CSV text (comma separated, ``\\n`` line ends)."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    return buf.getvalue()


def dataset_columns(results: Sequence[SceneResult]) -> dict[str, tuple[dict[str, float], int]]:
    """``{dataset: (pooled means, n_scored)}`` in suite order, plus :data:`ALL_COLUMN` for several datasets."""
    datasets = list(dict.fromkeys(r.ref.dataset for r in results))
    columns = {d: pooled([r for r in results if r.ref.dataset == d]) for d in datasets}
    if len(datasets) > 1:
        columns[ALL_COLUMN] = pooled(results)
    return columns


def table1(results: Sequence[SceneResult]) -> tuple[str, str]:
    """Table 1 of one setting as ``(markdown, csv)``: rows = the eight metrics + ``n_keyframes``, columns = datasets.

    The markdown shows 4 decimals; the CSV holds the exact values (``repr`` of the float).
    """
    columns = dataset_columns(results)
    header = ["metric", *columns]
    md_rows = [[m, *(_fmt(columns[c][0][m]) for c in columns)] for m in METRIC_NAMES]
    md_rows.append(["n_keyframes", *(str(columns[c][1]) for c in columns)])
    csv_rows = [[m, *(_exact(columns[c][0][m]) for c in columns)] for m in METRIC_NAMES]
    csv_rows.append(["n_keyframes", *(columns[c][1] for c in columns)])
    return markdown_table(header, md_rows), csv_text(header, csv_rows)


def scene_table(results: Sequence[SceneResult]) -> tuple[str, str]:
    """Per-scene table ``(markdown, csv)``: dataset, scene, n_keyframes, n_scored, the eight scene means."""
    header = ["dataset", "scene", "n_keyframes", "n_scored", *METRIC_NAMES]
    md = [[r.ref.dataset, r.ref.scene, r.n_keyframes, r.n_scored, *(_fmt(r.mean[m]) for m in METRIC_NAMES)]
          for r in results]
    cs = [[r.ref.dataset, r.ref.scene, r.n_keyframes, r.n_scored, *(_exact(r.mean[m]) for m in METRIC_NAMES)]
          for r in results]
    return markdown_table(header, md), csv_text(header, cs)


def frame_table(results: Sequence[SceneResult]) -> str:
    """Per-keyframe CSV: dataset, scene, frame_index, name, the eight metrics."""
    header = ["dataset", "scene", "frame_index", "name", *METRIC_NAMES]
    rows = [[r.ref.dataset, r.ref.scene, f["index"], f["name"], *(_exact(f[m]) for m in METRIC_NAMES)]
            for r in results for f in r.per_frame]
    return csv_text(header, rows)


def study_tables(by_setting: dict[Setting, Sequence[SceneResult]]) -> tuple[str, str]:
    """Tables 2/3 shape ``(markdown, csv)``: one row per setting.

    The markdown has the keyframes pooled over all datasets (the paper's ablations average over all test
    sequences); the CSV has one row per setting and dataset (and ``all``), long form.
    """
    header = ["setting", "keyframes", "measurement_frames", "n_keyframes", *METRIC_NAMES]
    md_rows = []
    csv_rows = []
    for setting, results in by_setting.items():
        means, n = pooled(results)
        md_rows.append([setting.label, setting.keyframes, setting.n_measurement, n,
                        *(_fmt(means[m]) for m in METRIC_NAMES)])
        columns = dataset_columns(results)
        if ALL_COLUMN not in columns:
            columns[ALL_COLUMN] = (means, n)
        for dataset, (dmeans, dn) in columns.items():
            csv_rows.append([setting.label, setting.keyframes, setting.n_measurement, dataset, dn,
                             *(_exact(dmeans[m]) for m in METRIC_NAMES)])
    csv_header = ["setting", "keyframes", "measurement_frames", "dataset", "n_keyframes", *METRIC_NAMES]
    return markdown_table(header, md_rows), csv_text(csv_header, csv_rows)


def plot_abs_rel(results: Sequence[SceneResult], title: str) -> bytes:
    """PNG bytes: per-keyframe abs-rel against the frame index, one panel per dataset, one line per scene."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    datasets = list(dict.fromkeys(r.ref.dataset for r in results)) or ["(none)"]
    fig = Figure(figsize=(9.0, 2.6 * len(datasets) + 0.6), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(datasets), 1, squeeze=False)[:, 0]
    for ax, dataset in zip(axes, datasets):
        scenes = [r for r in results if r.ref.dataset == dataset]
        for r in scenes:
            x = [f["index"] for f in r.per_frame]
            y = [f["abs_rel"] for f in r.per_frame]
            ax.plot(x, y, marker="." if len(x) < 60 else None, linewidth=1.0, label=r.ref.scene)
        ax.set_title(dataset, fontsize=10)
        ax.set_ylabel("abs-rel")
        ax.grid(True, alpha=0.3)
        if 0 < len(scenes) <= 12:
            ax.legend(fontsize=7, loc="best")
    axes[-1].set_xlabel("frame index in the sequence")
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def write_setting_outputs(out_dir: Path, setting: Setting, results: Sequence[SceneResult]) -> dict[str, Path]:
    """Write ``table1.md/.csv``, ``scenes.md/.csv``, ``frames.csv`` and ``abs_rel.png`` into ``out_dir``.

    Returns:
        ``{kind: path}`` of the written files.
    """
    from videomvs.io_utils import write_bytes_atomic, write_text_atomic

    out_dir = Path(out_dir)
    t_md, t_csv = table1(results)
    s_md, s_csv = scene_table(results)
    title = f"{setting.label}: keyframes {setting.keyframes}, {setting.n_measurement} measurement frame(s)"
    files = {
        "table1_md": out_dir / "table1.md",
        "table1_csv": out_dir / "table1.csv",
        "scenes_md": out_dir / "scenes.md",
        "scenes_csv": out_dir / "scenes.csv",
        "frames_csv": out_dir / "frames.csv",
        "plot": out_dir / "abs_rel.png",
    }
    write_text_atomic(files["table1_md"], f"# {title}\n\nKeyframes pooled over the scenes of each dataset.\n\n{t_md}")
    write_text_atomic(files["table1_csv"], t_csv)
    write_text_atomic(files["scenes_md"], f"# {title}: per scene\n\n{s_md}")
    write_text_atomic(files["scenes_csv"], s_csv)
    write_text_atomic(files["frames_csv"], frame_table(results))
    write_bytes_atomic(files["plot"], plot_abs_rel(results, title))
    return files
