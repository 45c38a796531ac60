"""Draw what orchestrator/results/foxglove-layout.json shows of a run.mcap at one moment, with matplotlib.

Foxglove's app is not reachable from the machines this was made on, so docs/processes.md's picture is this rendering of
the same channels, read back from the MCAP file (not from the run's CSV files): the 3D panel (vehicles, each one's
latest plan fading with its age, the leader's reference trail), the two error plots up to that moment, and the
last link messages of the table.

    python docs/foxglove_view.py RUN_DIR/run.mcap --at 35 --out docs/foxglove-view.png

Needs the dev extras (mcap, mcap-protobuf-support).
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from mcap.decoder import DecoderFactory as McapDecoderFactory  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from mcap_protobuf.decoder import DecoderFactory  # noqa: E402


class _Json(McapDecoderFactory):
    def decoder_for(self, message_encoding: str, schema: Any) -> Any:
        return json.loads if message_encoding == "json" else None


def _rgba(c: Any) -> tuple[float, float, float, float]:
    return (c.r, c.g, c.b, c.a)


def render(mcap_path: Path, at_s: float, out: Path) -> Path:
    """The view at ``at_s`` simulated seconds, as a PNG."""
    at_ns = round(at_s * 1e9)
    latest: dict[str, Any] = {}
    errors: dict[int, list[tuple[float, float, float]]] = defaultdict(list)
    trails: dict[int, list[tuple[float, float, float]]] = defaultdict(list)
    links: list[dict[str, Any]] = []
    with mcap_path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), _Json()])
        for _schema, channel, _message, decoded in reader.iter_decoded_messages(ending_at=at_ns):
            topic = channel.topic
            if topic == "/plans":
                for entity in decoded.entities:
                    latest[entity.id] = entity
            elif topic == "/reference":
                latest["reference"] = decoded.entities[0]
            elif topic == "/formation":
                for fol in decoded["followers"]:
                    errors[fol["id"]].append((decoded["t_s"], fol["distance_error_m"], fol["shape_error_m"]))
            elif topic.endswith("/pose"):
                p = decoded.pose.position
                trails[int(topic.split("/")[2])].append((p.x, p.y, p.z))
            elif topic == "/links":
                links.append(decoded)
    fig = plt.figure(figsize=(14, 7.5))
    grid = fig.add_gridspec(3, 5)
    ax3d = fig.add_subplot(grid[:, :3], projection="3d")
    colors = plt.get_cmap("tab10")
    for vid, trail in sorted(trails.items()):
        xs, ys, zs = zip(*trail, strict=True)
        ax3d.plot(xs[-40:], ys[-40:], zs[-40:], color=colors(vid - 1), lw=0.8, alpha=0.5)
        ax3d.scatter([xs[-1]], [ys[-1]], [zs[-1]], color=colors(vid - 1), s=60, marker="s", label=f"vehicle {vid}")
    for key, entity in latest.items():
        for line in entity.lines:
            pts = [(p.x, p.y, p.z) for p in line.points]
            if len(pts) > 1:
                xs, ys, zs = zip(*pts, strict=True)
                style = "k-" if key == "reference" else "-"
                kw = {} if key == "reference" else {"color": _rgba(line.color)[:3], "alpha": _rgba(line.color)[3]}
                ax3d.plot(xs, ys, zs, style, lw=2.2 if line.thickness > 0.05 else 1.0, **kw)
    ax3d.set_title(f"3D: vehicles, their latest plans (fading with age), the leader's reference · t = {at_s:.1f} s")
    ax3d.set_xlabel("x (m, east)")
    ax3d.set_ylabel("y (m, north)")
    ax3d.set_zlabel("z (m, up)")
    ax3d.legend(loc="upper left", fontsize=8)
    for row, (index, title) in enumerate(((1, "Distance error (m)"), (2, "Shape error (m)"))):
        ax = fig.add_subplot(grid[row, 3:])
        for vid, series in sorted(errors.items()):
            ax.plot([s[0] for s in series], [s[index] for s in series], color=colors(vid - 1), lw=1,
                    label=f"vehicle {vid}")
        ax.set_title(title, fontsize=10)
        ax.set_xlim(0, max(at_s, 1.0))
        ax.grid(alpha=0.3)
        if row == 0:
            ax.set_ylim(-1.0, 1.0)
            ax.legend(fontsize=7, ncol=2)
        else:
            ax.set_ylim(0.0, 1.5)
    table = fig.add_subplot(grid[2, 3:])
    table.axis("off")
    rows = [[m["src"], m["dst"], m["seq"], m["sent_step"], "dropped" if m["dropped"] else m["delivered_step"],
             "" if m["delay_steps"] is None else m["delay_steps"]] for m in links[-8:]]
    if rows:
        t = table.table(cellText=rows, colLabels=["src", "dst", "seq", "sent", "delivered", "delay (steps)"],
                        loc="center", fontsize=8)
        t.scale(1, 1.1)
    table.set_title("Link messages (the last 8)", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("mcap", type=Path)
    parser.add_argument("--at", type=float, default=35.0, help="simulated time to draw (s)")
    parser.add_argument("--out", type=Path, default=Path("foxglove-view.png"))
    ns = parser.parse_args()
    print(render(ns.mcap, ns.at, ns.out))


if __name__ == "__main__":
    main()
