"""``report.html``: one self-contained page (images inlined as base64) that shows a recommendation and why.

It leads with the decision (move, or keep the photo you took) and one sentence of why, then shows side by side the
best photo you took, its rendering and the recommended rendering (the decision compares the two renderings, made the
same way), with each attribute of both (the thesis's section 5.5 comparison), the heat-map, the top-k contact sheet,
the poses and the stage timings.
"""

from __future__ import annotations

import base64
import html
from datetime import datetime, timezone

import numpy as np

from server.pipeline.heatmap import jpeg_bytes, png_bytes

CSS = """
body{font:15px/1.45 system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0;color:#1d2329;background:#f5f6f8}
main{max-width:1180px;margin:0 auto;padding:24px}
h1{font-size:26px;margin:0 0 4px} h2{font-size:19px;margin:28px 0 10px}
.sub{color:#5b6670;margin:0 0 18px}
.card{background:#fff;border-radius:10px;box-shadow:0 1px 3px rgba(0,0,0,.08);padding:16px 18px;margin:12px 0}
.pair{display:grid;grid-template-columns:1fr 1fr;gap:16px}
.pair figure{margin:0} figure img{width:100%;border-radius:6px;display:block}
figcaption{margin-top:6px;font-size:14px;color:#333}
.score{font-size:22px;font-weight:600} .muted{color:#6b7680;font-size:13px}
img.full{max-width:100%;display:block;margin:0 auto}
table{border-collapse:collapse;width:100%;font-size:14px}
th,td{text-align:left;padding:4px 8px;border-bottom:1px solid #e6e8eb;vertical-align:middle}
th{font-weight:600;color:#46505a} td.num{text-align:right;font-variant-numeric:tabular-nums;white-space:nowrap}
.bar{position:relative;height:10px;background:#eef0f3;border-radius:5px;min-width:120px}
.bar span{position:absolute;top:0;height:10px;border-radius:5px}
.pos{background:#2a9d8f}.neg{background:#e76f51}
.kpi{display:flex;gap:28px;flex-wrap:wrap} .kpi div b{display:block;font-size:20px}
code,pre{font:12px/1.4 ui-monospace,Menlo,Consolas,monospace} pre{white-space:pre-wrap;margin:0}
.up{color:#1b7f4b;font-weight:600}.down{color:#b23b2a;font-weight:600}
.trio{display:grid;grid-template-columns:1fr 1fr 1fr;gap:14px} .trio figure{margin:0}
.verdict{font-size:18px;font-weight:600} .verdict.keep{color:#8a5a00} .verdict.move{color:#1b7f4b}
"""


def data_uri(rgb: np.ndarray, fmt: str = "png") -> str:
    """``data:`` URI of an RGB uint8 image (PNG, or JPEG for photos)."""
    data = jpeg_bytes(rgb) if fmt == "jpeg" else png_bytes(rgb)
    return f"data:image/{fmt};base64,{base64.b64encode(data).decode('ascii')}"


KIND_WORDS = {"grid": "grid", "arc": "semi-cylinder", "refine": "refined", "basis": "basis"}


def _kind(entry: dict) -> str:
    return KIND_WORDS.get(entry.get("kind", ""), entry.get("kind", "novel"))


def _e(x) -> str:
    return html.escape(str(x))


def _fmt(v, digits=3) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def _bar(v) -> str:
    """A centred bar for a value in [-1, 1]."""
    if v is None:
        return ""
    v = max(-1.0, min(1.0, float(v)))
    width = abs(v) * 50
    left = 50 if v >= 0 else 50 - width
    return (
        f'<div class="bar"><span class="{"pos" if v >= 0 else "neg"}" '
        f'style="left:{left:.1f}%;width:{width:.1f}%"></span></div>'
    )


SUBJECT_ROWS = (
    ("inside", "the 3D subject: share inside the frame"),
    ("placement", "the 3D subject: placement"),
    ("facing", "the 3D subject: how much of it faces the camera"),
)


def _row(label: str, b, a) -> str:
    diff = "" if a is None or b is None else f'<span class="{"up" if a >= b else "down"}">{a - b:+.2f}</span>'
    return (
        f"<tr><td>{_e(label)}</td><td class=num>{_fmt(b, 2)}</td><td>{_bar(b)}</td>"
        f"<td class=num>{_fmt(a, 2)}</td><td>{_bar(a)}</td><td class=num>{diff}</td></tr>"
    )


def attribute_table(novel: dict, basis: dict) -> str:
    """Rows of every attribute of the best novel view and the best basis view, with the difference; first the 3D
    subject's framing (what the decision uses), then the image attributes, whose composition rows are about the
    image's most salient region, which need not be the 3D subject (on fox it is often a rose on the wallpaper)."""
    rows = []
    ns, bs = novel.get("subject") or {}, basis.get("subject") or {}
    for key, label in SUBJECT_ROWS:
        if ns.get(key) is not None or bs.get(key) is not None:
            rows.append(_row(label, bs.get(key), ns.get(key)))
    novel_attrs, basis_attrs = novel.get("attributes", {}), basis.get("attributes", {})
    attrs = list(novel_attrs) + [k for k in basis_attrs if k not in novel_attrs]
    if rows and attrs:
        rows.append(
            "<tr><td colspan=6 class=muted>image attributes (the photo score; the composition ones follow the "
            "most salient region of the image)</td></tr>"
        )
    for name in attrs:
        rows.append(_row(name.replace("_", " "), basis_attrs.get(name), novel_attrs.get(name)))
    if not attrs:
        rows.append("<tr><td colspan=6 class=muted>this aesthetic model reports no named attributes</td></tr>")
    return (
        "<table><tr><th>attribute</th><th class=num>your photo (rendered)</th><th></th>"
        "<th class=num>recommended</th><th></th><th class=num>difference</th></tr>" + "".join(rows) + "</table>"
    )


def _pose_text(entry: dict) -> str:
    m = np.asarray(entry["cam_from_world"], dtype=np.float64)
    centre = -m[:, :3].T @ m[:, 3]
    forward = m[2, :3]
    return (
        f"centre ({centre[0]:+.3f}, {centre[1]:+.3f}, {centre[2]:+.3f}), "
        f"looking ({forward[0]:+.2f}, {forward[1]:+.2f}, {forward[2]:+.2f})"
    )


def render_report(
    doc: dict,
    *,
    heatmap: np.ndarray,
    best: np.ndarray,
    best_basis: np.ndarray,
    top: np.ndarray,
    title: str = "Vantage recommendation",
    scene_summary: str = "",
    kept_render: np.ndarray | None = None,
) -> str:
    """The HTML text of the report for a ``vantage.result/1`` document and its images (RGB uint8): ``best_basis`` is
    the best photo taken, ``kept_render`` its rendering, ``best`` the recommended rendering."""
    b, bb = doc["best"], doc["best_basis"]
    kept = doc.get("best_captured") or {}
    s = doc.get("summary", {})
    gain = s.get("refine_gain")
    decision = doc.get("decision", "move")
    g = b.get("gain") or {}
    vp, kvp = b.get("viewpoint") or {}, kept.get("viewpoint") or {}
    timings = doc.get("timings", {})
    total = s.get("total_seconds", sum(v for v in timings.values() if v))
    timing_rows = "".join(f"<tr><td>{_e(k)}</td><td class=num>{_fmt(v, 2)} s</td></tr>" for k, v in timings.items())
    top_rows = "".join(
        f"<tr><td>#{i + 1}</td><td class=num>{_fmt((t.get('viewpoint') or {}).get('mean'))}</td>"
        f"<td class=num>{_fmt(t['overall'])}</td><td class=num>{t['rating']}/10</td>"
        f"<td>{_e(_kind(t))}</td><td class=num>{_fmt(t.get('coverage'), 3)}</td>"
        f"<td><code>{_e(_pose_text(t))}</code></td></tr>"
        for i, t in enumerate(doc.get("top", []))
    )
    ar = ""
    target = doc.get("target") or b
    if target.get("ar_world_from_cam"):
        ar = (
            f"<p>Guidance target in the phone's AR frame (WebXR <code>world_from_cam</code>, column-major):</p>"
            f"<pre>{_e(', '.join(f'{v:.4f}' for v in target['ar_world_from_cam']))}</pre>"
        )
    versions = ", ".join(
        f"{_e(k)} {_e(v if not isinstance(v, dict) else ' '.join(map(str, v.values())))}"
        for k, v in doc.get("versions", {}).items()
    )
    when = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    photo_no = (kept.get("index", bb.get("index", 0)) or 0) + 1
    headline = (
        f"Keep your photo {photo_no}: it is already the best view found"
        if decision == "keep_photo"
        else f"Move: the recommended view beats your photo {photo_no}"
    )
    rendered_kept = (
        ""
        if kept_render is None
        else f"""
 <figure><img alt="rendering at your photo's pose" src="{data_uri(kept_render, "jpeg")}">
  <figcaption><span class=score>{_fmt(kvp.get("mean"))}</span> ± {_fmt(kvp.get("spread"))} · the same pose, rendered
  (what the decision compares)</figcaption></figure>"""
    )
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width,initial-scale=1">
<title>{_e(title)}</title><style>{CSS}</style></head>
<body><main>
<h1>{_e(title)}</h1>
<p class="sub">{_e(scene_summary)} · generated {when}</p>
<div class="card"><p class="verdict {"keep" if decision == "keep_photo" else "move"}">{_e(headline)}</p>
<p>{_e(doc.get("why", ""))}</p></div>
<div class="card kpi">
 <div><b>{"–" if g.get("mean") is None else f"{g['mean']:+.3f} ± {g.get('sigma', 0):.3f}"}</b><span class=muted>gain of the best move over photo {photo_no} (viewpoint objective; had to beat {_fmt(g.get("threshold"))})</span></div>
 <div><b>{_fmt(vp.get("mean"))}</b><span class=muted>best move, viewpoint objective</span></div>
 <div><b>{_fmt(b["overall"])}</b><span class=muted>best move, photo score ({b["rating"]}/10)</span></div>
 <div><b>{_fmt(bb["overall"])}</b><span class=muted>photo {photo_no}, photo score ({bb["rating"]}/10)</span></div>
 <div><b>{"–" if gain is None else f"{gain:+.4f}"}</b><span class=muted>gain from local refinement</span></div>
 <div><b>{s.get("valid_candidates", "–")} / {s.get("candidates", s.get("candidates_rendered", "–"))}</b><span class=muted>valid / all candidates ({s.get("candidates_rendered", "–")} fully rendered, {s.get("captured_candidates", 0)} of them your poses; {s.get("beyond_reach", 0)} beyond the renderer's reach of your photos, not ranked)</span></div>
 <div><b>{_fmt(total, 1)} s</b><span class=muted>total time</span></div>
</div>

<h2>Your best photo, its rendering, and the recommended view</h2>
<div class="card"><div class="trio">
 <figure><img alt="your best photo" src="{data_uri(best_basis, "jpeg")}">
  <figcaption>your photo {photo_no} <code>{_e(bb.get("name", ""))}</code> · photo score {_fmt(bb["overall"])}</figcaption></figure>{rendered_kept}
 <figure><img alt="recommended view" src="{data_uri(best, "jpeg")}">
  <figcaption><span class=score>{_fmt(vp.get("mean"))}</span> ± {_fmt(vp.get("spread"))} · best move ({_e(_kind(b))} view, coverage {_fmt(b.get("coverage"), 3)})</figcaption></figure>
</div>
<p class=muted>Viewpoints are compared through renderings made the same way (same MPIs, resolution and blending), with
the viewpoint objective: the learned model on a lightly blurred, shift-averaged image (blind to rendering artefacts)
plus the framing of the 3D subject. The photo score (quality included) is for photographs and is not used to decide.</p>
<h2 style="margin-top:18px">Attributes of the two renderings (−1 hurts … +1 helps)</h2>
{attribute_table(b, kept or bb)}
</div>

<h2>Where to stand</h2>
<div class="card">
<p>Best move: <code>{_e(_pose_text(b))}</code> ({b["width"]}×{b["height"]} px, scene frame, OpenCV axes).</p>
<pre>cam_from_world = {_e(b["cam_from_world"])}
K = {_e(b["K"])}</pre>
{ar}
</div>

<h2>Heat-map</h2>
<div class="card"><img class="full" alt="heat-map" src="{data_uri(heatmap)}">
<p class=muted>Each cell is the best valid score over the orientations tried at that position of the grid in the mean
camera frame (x right, y down, as seen from behind the cameras); hatched cells had no rendering with coverage ≥ 0.97
(candidates whose cheap low-resolution rendering already showed holes were not rendered in full).</p></div>

<h2>Top {len(doc.get("top", []))}</h2>
<div class="card"><img class="full" alt="top views" src="{data_uri(top, "jpeg")}">
<table><tr><th>rank</th><th class=num>viewpoint</th><th class=num>photo score</th><th class=num>rating</th><th>kind</th><th class=num>coverage</th><th>pose</th></tr>{top_rows}</table></div>

<h2>Timings</h2>
<div class="card"><table>{timing_rows}<tr><th>total</th><th class=num>{_fmt(total, 2)} s</th></tr></table>
<p class=muted>{versions}</p></div>
</main></body></html>
"""  # noqa: E501 (the page's template: its lines are the page's lines)
