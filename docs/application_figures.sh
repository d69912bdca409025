#!/usr/bin/env bash
# Regenerates the pictures of docs/applications.md with the omnimap commands themselves:
#   bash docs/application_figures.sh [WORK_DIR]
# Maps the synthetic room (320x240, 60 frames, oracle masks, a short Gaussian schedule; ~3 min
# on 2 cores), then edits, renders, plans and asks on it. Needs the README's set-up (.venv).
set -euo pipefail
cd "$(dirname "$0")/.."
work="${1:-$(mktemp -d)}"
omnimap=".venv/bin/omnimap"
"$omnimap" run experiment=tiny segmenter=dataset_masks encoder=sbert segmenter.miss_prob=0 segmenter.split_prob=0 \
  segmenter.merge_prob=0 segmenter.boundary_jitter=0 segmenter.wrong_caption_prob=0 segmenter.captions=class_names fusion.cadence=frames fusion.instance_skip=1 \
  gaussians=incremental gaussians.warmup_iters=300 gaussians.post_iters=1000 dataset.width=320 dataset.height=240 \
  dataset.focal=260 dataset.num_frames=60 eval.enabled=false output_dir="$work/map"
"$omnimap" edit map="$work/map" object=box op=duplicate offset=[-0.5,0.1,0] yaw_deg=30 out="$work/edited"
"$omnimap" edit map="$work/edited" object=chair op=recolor color=[0.9,0.15,0.1] out="$work/edited2"
# the mapped camera that sees the edited objects best, as a NICE-SLAM traj.txt line (row-major camera-to-world)
.venv/bin/python - "$work" > "$work/view.txt" <<'PY'
import json, sys
from pathlib import Path
import numpy as np, torch
from omnimap_core.gaussians.ply import read_gaussians_ply
from omnimap_core.interfaces import RenderCamera
from omnimap_core.registry import PluginRegistry
work = Path(sys.argv[1])
cams = json.loads((work / "edited2" / "trajectory.json").read_text())
edits = json.loads((work / "edited2" / "edit.json").read_text())["edits"]
wanted = [e["instance"] for e in edits] + [e["new_instance"] for e in edits if "new_instance" in e]
splats = read_gaussians_ply(work / "edited2" / "gaussians.ply")
_, rasterizer = PluginRegistry().build_default("rasterizer", "auto")
def seen(T):
    camera = RenderCamera.from_numpy(np.array(cams["K"]), np.array(T), cams["width"], cams["height"])
    with torch.no_grad():
        ids = rasterizer.render(splats, camera, torch.zeros(3)).instance.numpy()
    return min(int((ids == i).sum()) for i in wanted)
best = max(cams["frames"].values(), key=seen)
print(" ".join(str(v) for row in best for v in row))
PY
"$omnimap" render map="$work/map" poses="$work/view.txt" out="$work/before"
"$omnimap" render map="$work/edited2" poses="$work/view.txt" out="$work/after"
"$omnimap" navigate map="$work/map" start=[0.9,-0.6] goal=cabinet out="$work/nav"
"$omnimap" measure map="$work/map" object=table > "$work/measure.json"
"$omnimap" ask map="$work/map" question="what colour is the chair?" out="$work/ask" > "$work/ask.json"
cp "$work/before/rgb/000000.png" docs/img/edit_before.png
cp "$work/after/rgb/000000.png" docs/img/edit_after.png
cp "$work/nav/path.png" docs/img/navigate_path.png
cp "$work/ask/view.png" docs/img/ask_view.png
.venv/bin/python -c "import json, sys; a = json.load(open(sys.argv[1])); print(a['answer'], a['evidence']['viewpoint_source'], round(a['visible_fraction'], 2))" "$work/ask.json"
echo "figures from $work"
