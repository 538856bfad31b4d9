"""`d4d stats --report DIR`: an HTML page with PNG plots of a dataset's statistics.

index.html shows counts per source and embodiment, coverage, annotation versions, depth,
flow-magnitude and motion-score histograms, state/action quantile ranges, caption lengths
and vocabulary, and RGB / depth / flow thumbnails side by side for a few sample frames
(the only frames it decodes). It also writes stats.json (LeRobot layout) and
dataset_stats.json (everything `d4d stats --json` prints).
"""

from __future__ import annotations

import html
import json
from pathlib import Path
from typing import Any

import numpy as np

from datasets4d.core.dataset import Dataset
from datasets4d.errors import D4DError
from datasets4d.summaries.stats import QKEYS, STATIC_MOTION, compute_stats, lerobot_stats, load_episodes

CSS = """
body { font-family: system-ui, sans-serif; margin: 24px; color: #222; max-width: 1150px; }
h1 { font-size: 22px; } h2 { font-size: 17px; margin-top: 28px; border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; font-size: 13px; margin: 8px 0; }
td, th { border: 1px solid #ccc; padding: 3px 8px; text-align: right; } th { background: #f2f2f2; }
td.l, th.l { text-align: left; }
img.plot { max-width: 100%; border: 1px solid #eee; margin: 6px 0; }
.empty { font-size: 18px; padding: 16px; background: #fff4e0; border: 1px solid #f0c060; }
.caption { font-size: 12px; color: #555; }
"""


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    _plt().close(fig)
    return path.name


def _table(header: list[str], rows: list[list[Any]], left: int = 1) -> str:
    def cell(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.4g}"
        return html.escape("-" if v is None else str(v))

    th = "".join(f'<th class="{"l" if i < left else ""}">{html.escape(h)}</th>' for i, h in enumerate(header))
    body = "".join(
        "<tr>" + "".join(f'<td class="{"l" if i < left else ""}">{cell(v)}</td>' for i, v in enumerate(r)) + "</tr>"
        for r in rows
    )
    return f"<table><tr>{th}</tr>{body}</table>"


# ----- plots ---------------------------------------------------------------------------------


def plot_groups(st: dict, out: Path) -> str:
    plt = _plt()
    fig, axes = plt.subplots(2, 3, figsize=(12, 4.6))
    for row, key in enumerate(("sources", "embodiments")):
        groups = st[key]
        names = list(groups)
        for col, metric in enumerate(("episodes", "frames", "hours")):
            ax = axes[row, col]
            ax.bar(names, [groups[n][metric] for n in names], color="#4c78a8" if row == 0 else "#f58518")
            ax.set_title(f"{metric} per {key[:-1]}")
            ax.tick_params(axis="x", rotation=30)
    return _save(fig, out / "groups.png")


def plot_histograms(
    title: str, items: dict[str, dict], unit: str, out: Path, name: str, log: bool = False
) -> str | None:
    items = {k: v for k, v in items.items() if v and v.get("histogram")}
    if not items:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 3.6))
    for label, v in items.items():
        h = v["histogram"]
        edges = np.array(h["edges"])
        counts = np.array(h["counts"], np.float64)
        ax.stairs(counts / max(counts.sum(), 1), edges, label=label, linewidth=1.5)
    ax.set_xlabel(unit)
    ax.set_ylabel("fraction of valid pixels")
    if log:
        ax.set_yscale("log")
    ax.set_title(title)
    ax.legend(fontsize=8)
    return _save(fig, out / name)


def plot_motion(st: dict, out: Path) -> str | None:
    scores = (st.get("motion") or {}).get("scores")
    if not scores:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 3.2))
    ax.hist(list(scores.values()), bins=min(40, max(5, len(scores))), color="#54a24b")
    ax.axvline(STATIC_MOTION, color="red", linestyle="--", label=f"static < {STATIC_MOTION}")
    ax.set_xlabel("motion score (percent of image diagonal per frame)")
    ax.set_ylabel("episodes")
    ax.set_title("motion score per episode")
    ax.legend(fontsize=8)
    return _save(fig, out / "motion.png")


def plot_vectors(st: dict, out: Path) -> str | None:
    vecs = {k: st[k] for k in ("state", "action") if st.get(k) and "q50" in st[k]}
    if not vecs:
        return None
    plt = _plt()
    fig, axes = plt.subplots(1, len(vecs), figsize=(6 * len(vecs), 3.4), squeeze=False)
    for ax, (key, v) in zip(axes[0], vecs.items()):
        x = np.arange(v["dim"])
        ax.vlines(x, v["min"], v["max"], color="#bbb", linewidth=1, label="min-max")
        ax.vlines(x, v["q01"], v["q99"], color="#4c78a8", linewidth=3, label="q01-q99")
        ax.vlines(x, v["q10"], v["q90"], color="#1f3f66", linewidth=7, label="q10-q90")
        ax.plot(x, v["q50"], "o", color="#f58518", label="median")
        ax.set_xticks(x, v.get("names") or [str(i) for i in x], rotation=30, fontsize=8)
        ax.set_title(f"{key}: quantiles per dimension")
        ax.legend(fontsize=7)
    return _save(fig, out / "state_action.png")


def plot_text(st: dict, out: Path) -> str | None:
    items = {
        k: v for k, v in list(st["captions"].items()) + [("tasks", st["tasks"])] if v and v.get("length_histogram")
    }
    if not items:
        return None
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.4))
    for label, v in items.items():
        h = v["length_histogram"]
        axes[0].bar([int(k) for k in h], list(h.values()), alpha=0.6, label=label)
    axes[0].set_xlabel("words per caption")
    axes[0].set_title("caption / task length")
    axes[0].legend(fontsize=8)
    first = next(iter(items.values()))
    words = first["top_words"][:15]
    axes[1].barh([w for w, _ in words][::-1], [c for _, c in words][::-1], color="#72b7b2")
    axes[1].set_title(f"top words ({next(iter(items))})")
    return _save(fig, out / "text.png")


# ----- thumbnails ------------------------------------------------------------------------------


def _label(img: np.ndarray, text: str) -> np.ndarray:
    import cv2

    out = np.ascontiguousarray(img.copy())
    scale = img.shape[0] / 320
    org = (5, int(24 * scale) + 4)
    cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def sample_panels(ds: Dataset, episode: int, camera: str, frame: int) -> list[tuple[str, np.ndarray]]:
    """(label, RGB uint8 image) panels of one frame: rgb, depth and flow where the dataset has them."""
    from datasets4d.util.colorize import depth_to_rgb, flow_to_rgb

    panels = [("rgb", ds.read_window(episode, camera, frame, 1, ["rgb"])["rgb"][0])]
    depth = _first_depth(ds, episode, camera, frame)
    if depth is not None:
        panels.append((depth[0], depth_to_rgb(depth[1])))
    for name, entry in ds.annotations().items():
        if entry.get("kind") == "flow" and (episode, camera) in ds.annotation_index(name):
            col = next(iter(entry["columns"]))
            flow = ds.read_window(episode, camera, frame, 1, [f"{name}/{col}"])[f"{name}/{col}"][0]
            panels.append((name, flow_to_rgb(flow)))
            break
    return panels


def _first_depth(ds: Dataset, episode: int, camera: str, frame: int):
    row = ds.frames.take([ds.episode_info(episode).row(camera, frame)], columns=["depth"])
    if row["depth"][0].is_valid:
        return "depth", ds.read_window(episode, camera, frame, 1, ["depth"])["depth"][0]
    for name, entry in ds.annotations().items():
        if entry.get("kind") == "depth" and (episode, camera) in ds.annotation_index(name):
            col = "depth" if "depth" in entry["columns"] else next(iter(entry["columns"]))
            return name, ds.read_window(episode, camera, frame, 1, [f"{name}/{col}"])[f"{name}/{col}"][0]
    return None


def write_thumbnails(ds: Dataset, rows: list[dict], out: Path, samples: int = 4, height: int = 160) -> list[dict]:
    """PNG strips (RGB | depth | flow) of the middle frame of up to `samples` episodes, spread evenly."""
    import cv2

    picks = [rows[i] for i in sorted({int(round(x)) for x in np.linspace(0, len(rows) - 1, min(samples, len(rows)))})]
    thumbs = []
    for r in picks:
        cam = r["cameras"][0]
        frame = r["num_frames"] // 2
        try:
            panels = sample_panels(ds, r["episode"], cam, frame)
        except D4DError:
            continue
        scaled = []
        for label, img in panels:
            w = max(1, int(round(img.shape[1] * height / img.shape[0])))
            scaled.append(_label(cv2.resize(img, (w, height), interpolation=cv2.INTER_AREA), label))
        gap = np.full((height, 6, 3), 255, np.uint8)
        strip = np.concatenate([x for s in scaled for x in (s, gap)][:-1], axis=1)
        name = f"thumb_{r['episode']}.png"
        cv2.imwrite(str(out / name), cv2.cvtColor(strip, cv2.COLOR_RGB2BGR))
        thumbs.append(
            {
                "file": name,
                "episode": r["episode"],
                "camera": cam,
                "frame": frame,
                "panels": [p[0] for p in panels],
                "task": r["task"],
                "source": r["source"],
            }
        )
    return thumbs


# ----- the page ----------------------------------------------------------------------------------


def write_report(
    ds: Dataset, out_dir: str, stats: dict | None = None, episodes: list[dict] | None = None, samples: int = 4
) -> Path:
    """Write DIR/index.html (+ PNGs, stats.json, dataset_stats.json); returns the index path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = load_episodes(ds) if episodes is None else episodes
    st = compute_stats(ds, episodes=rows) if stats is None else stats
    (out / "dataset_stats.json").write_text(json.dumps(st, indent=1, default=str))
    (out / "stats.json").write_text(json.dumps(lerobot_stats(ds, rows), indent=1))
    title = f"datasets4d report: {html.escape(ds.uri)}"
    parts = [
        f"<h1>{title}</h1>",
        f'<p class="caption">commit {st["commit"]}, format {ds.card.get("format_version")}, '
        f"updated {html.escape(str(ds.card.get('updated_at')))}</p>",
    ]
    if st["empty"]:
        parts.append(
            '<p class="empty" id="empty">This dataset is empty: it holds no episodes yet. '
            "Add some with <code>d4d ingest URI --into DS</code>.</p>"
        )
    else:
        parts += _body(ds, st, rows, out, samples)
    page = (
        f"<!doctype html><html><head><meta charset='utf-8'><title>{title}</title><style>{CSS}</style></head><body>"
        + "\n".join(parts)
        + "</body></html>"
    )
    index = out / "index.html"
    index.write_text(page)
    return index


def _img(name: str | None, alt: str) -> str:
    return f'<img class="plot" src="{name}" alt="{html.escape(alt)}">' if name else ""


def _body(ds: Dataset, st: dict, rows: list[dict], out: Path, samples: int) -> list[str]:
    p = [
        f"<p><b>{st['episodes']}</b> episodes, <b>{st['frames']}</b> frames ({st['camera_frames']} camera frames), "
        f"<b>{st['hours']:.4g}</b> hours; resolutions {html.escape(', '.join(st['resolutions']))}; "
        f"fps {html.escape(', '.join(st['fps']))}.</p>"
    ]
    p.append("<h2>Sources and embodiments</h2>")
    p.append(
        _table(
            ["source", "episodes", "frames", "hours"],
            [[k, v["episodes"], v["frames"], v["hours"]] for k, v in st["sources"].items()],
        )
    )
    p.append(
        _table(
            ["embodiment", "episodes", "frames", "hours"],
            [[k, v["episodes"], v["frames"], v["hours"]] for k, v in st["embodiments"].items()],
        )
    )
    p.append(_img(plot_groups(st, out), "per-source and per-embodiment counts"))
    p.append("<h2>Coverage</h2>")
    cov = st["coverage"]
    p.append(
        _table(
            ["modality", "frames", "fraction"],
            [[k, v["frames"], f"{v['fraction']:.1%}"] for k, v in cov.items() if k != "annotations"],
        )
    )
    if st["annotations"]:
        p.append(
            _table(
                ["annotation", "kind", "plugin", "version", "model", "episodes", "coverage", "failed"],
                [
                    [
                        n,
                        a["kind"],
                        a["plugin"],
                        a["plugin_version"],
                        a["model_id"],
                        cov["annotations"][n]["episodes"],
                        f"{cov['annotations'][n]['fraction']:.1%}",
                        a["failed_episodes"],
                    ]
                    for n, a in st["annotations"].items()
                ],
            )
        )
    thumbs = write_thumbnails(ds, rows, out, samples)
    if thumbs:
        p.append("<h2>Sample frames</h2>")
        for t in thumbs:
            p.append(
                f'<p class="caption">episode {t["episode"]} ({html.escape(t["source"])}), camera {html.escape(t["camera"])}, '
                f"frame {t['frame']}: {html.escape(' | '.join(t['panels']))} — {html.escape(t['task'] or '')}</p>"
            )
            p.append(_img(t["file"], f"episode {t['episode']} sample"))
    if st["depth"]:
        p.append("<h2>Depth</h2>")
        p.append(
            _table(
                ["depth", "valid", "min m", "max m", "mean m", *QKEYS],
                [
                    [k, f"{v['valid_fraction']:.1%}", v["min_m"], v["max_m"], v["mean_m"], *[v.get(q) for q in QKEYS]]
                    for k, v in st["depth"].items()
                ],
            )
        )
        p.append(
            _img(plot_histograms("depth distribution", st["depth"], "metres", out, "depth.png"), "depth histogram")
        )
    if st["flow"]:
        p.append("<h2>Optical flow and motion</h2>")
        p.append(
            _table(
                ["flow", "valid", "mean px", *QKEYS, "motion mean", "static episodes"],
                [
                    [
                        k,
                        f"{v.get('valid_fraction', 0):.1%}",
                        v.get("mean_px"),
                        *[v.get(q) for q in QKEYS],
                        (v.get("motion_score") or {}).get("mean"),
                        (v.get("motion_score") or {}).get("static_episodes"),
                    ]
                    for k, v in st["flow"].items()
                ],
            )
        )
        p.append(
            _img(
                plot_histograms("flow magnitude", st["flow"], "pixels per frame", out, "flow.png", log=True),
                "flow magnitude histogram",
            )
        )
        p.append(_img(plot_motion(st, out), "motion score histogram"))
        least = (st.get("motion") or {}).get("least") or []
        if least:
            p.append(
                _table(["least moving episode", "motion score"], [[x["episode"], x["motion_score"]] for x in least])
            )
    if st["sceneflow"]:
        p.append("<h2>Scene flow</h2>")
        p.append(
            _table(
                ["scene flow", "valid", "mean m", *QKEYS],
                [
                    [k, f"{v['valid_fraction']:.1%}", v["mean_m"], *[v.get(q) for q in QKEYS]]
                    for k, v in st["sceneflow"].items()
                ],
            )
        )
    texts = [(k, v) for k, v in list(st["captions"].items()) + [("tasks", st["tasks"])] if v and v.get("count")]
    if texts:
        p.append("<h2>Captions and tasks</h2>")
        p.append(
            _table(
                ["text", "distinct", "mean words", "min", "max", "vocabulary", "top words"],
                [
                    [
                        k,
                        v["count"],
                        v.get("length_words", {}).get("mean"),
                        v.get("length_words", {}).get("min"),
                        v.get("length_words", {}).get("max"),
                        v["vocabulary_size"],
                        " ".join(w for w, _ in v["top_words"][:12]),
                    ]
                    for k, v in texts
                ],
            )
        )
        p.append(_img(plot_text(st, out), "caption lengths and vocabulary"))
    vec_rows = []
    for key in ("state", "action"):
        v = st.get(key)
        if v:
            names = v.get("names") or [str(i) for i in range(v["dim"])]
            for i in range(v["dim"]):
                vec_rows.append(
                    [
                        f"{key}[{names[i]}]",
                        v["mean"][i],
                        v["std"][i],
                        v["min"][i],
                        v["max"][i],
                        *[v[q][i] if q in v else None for q in QKEYS],
                    ]
                )
    if vec_rows:
        p.append("<h2>State and action</h2>")
        p.append(_table(["dimension", "mean", "std", "min", "max", *QKEYS], vec_rows))
        p.append(_img(plot_vectors(st, out), "state and action quantiles"))
    p.append(
        '<p class="caption">Quantiles are merged across episodes through mergeable sketches (never averaged); '
        'files: <a href="stats.json">stats.json</a> (LeRobot layout), <a href="dataset_stats.json">dataset_stats.json</a>.</p>'
    )
    return [x for x in p if x]


def stats_report(ds_uri: str, report_dir: str, echo: bool = True) -> Path:
    """Print the stats summary of a dataset and write its HTML report (what `d4d demo` ends with)."""
    from datasets4d.summaries.stats import format_stats

    ds = Dataset.open(ds_uri)
    rows = load_episodes(ds)
    st = compute_stats(ds, episodes=rows)
    index = write_report(ds, report_dir, stats=st, episodes=rows)
    if echo:
        print(format_stats(st))
        print(f"  report: {index}  (open it in a browser)")
    return index
