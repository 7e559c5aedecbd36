"""The Markdown report of a scene fit (``startrack fit-scene --report REPORT.md``): every estimate and
the per-frame measurements of the real frames, from the JSON report of :mod:`startrack.app.twin.fit`."""

from __future__ import annotations


def format_value(v) -> str:
    """A report cell: floats to 4 significant digits, lists bracketed, None as a dash."""
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(format_value(x) for x in v) + "]"
    return str(v)


def report_markdown(report: dict) -> str:
    """Markdown text: the estimates table, then one row per frame."""
    lines = [
        f"# Camera twin of `{report['folder']}`",
        "",
        f"Scene `{report['scene']}`; camera: {report['camera']}; sensor model: {report['sensor_mode']}.",
        "",
        "| term | value | ± 1σ | status | how |",
        "|---|---|---|---|---|",
    ]
    for key, e in report["estimates"].items():
        note = str(e["note"]).replace("|", "/")
        lines.append(f"| `{key}` | {format_value(e['value'])} | {format_value(e['sigma'])} | {e['status']} | {note} |")
    lines += [
        "",
        "## Frames",
        "",
        "| frame | identified | detections | stars | false | background ADU | noise ADU | PSF σ px | sky e/s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for f in report["frames"]:
        lines.append(
            f"| {f['name']} | {'yes' if f['identified'] else 'no'} | {f['detections']} | {f['identified_stars']} | "
            f"{f['false_detections']} | {format_value(f['background_adu'])} | {format_value(f['noise_adu'])} | "
            f"{format_value(f['psf_sigma_px'])} | {format_value(f['sky_e_per_s'])} |"
        )
    return "\n".join(lines) + "\n"


__all__ = ["report_markdown"]
