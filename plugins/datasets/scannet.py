"""``scannet``: ScanNet as exported by its SensReader (``export_sampled_data``).

    <root>/color/N.jpg                  colour (resized to the depth resolution when larger)
    <root>/depth/N.png                  16-bit depth in millimetres
    <root>/pose/N.txt                   4x4 camera-to-world; frames with non-finite entries
                                        (ScanNet has -inf poses) are skipped with a warning
    <root>/intrinsic/intrinsic_depth.txt   4x4 (the top-left 3x3 is K of the depth camera)
    <root>/intrinsic/intrinsic_color.txt   4x4, checked to exist (colour is resampled to depth)
    optional <root>/instance-filt/N.png, <root>/label-filt/N.png   GT instance and class ids, with
    a class table: a TSV with an ``id`` column and a name column (``category`` as in ScanNet's
    scannetv2-labels.combined.tsv, or ``name``), or a plain two-column ``id name`` table;
    ``class_table`` names it, else the single ``*.tsv`` in <root> is used.
"""

from __future__ import annotations

import csv
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
from omegaconf import MISSING

from omnimap_core.interfaces.errors import DatasetError
from omnimap_core.interfaces import PluginSpec, hookimpl
from .posefiles import check_pose, read_intrinsics, read_matrix, read_text

from ._sequence import FileSequenceSource, FrameRecord, SequenceOptions

log = logging.getLogger(__name__)


@dataclass
class ScanNetConfig(SequenceOptions):
    root: str = MISSING
    #: raw depth units per metre (millimetres)
    depth_scale: float = 1000.0
    #: class table for label-filt ids (null = the single *.tsv in root, if any)
    class_table: Optional[str] = None


def read_class_table(path: Path) -> dict[int, str]:
    """id -> name from a ScanNet label TSV (``id`` + ``category``/``name`` columns) or ``id name`` lines."""
    text = read_text(path)
    lines = [line for line in text.splitlines() if line.strip()]
    if not lines:
        raise DatasetError(f"class table {path} is empty")
    header = lines[0].split("\t")
    names: dict[int, str] = {}
    if "id" in header:
        name_column = next((c for c in ("category", "name", "raw_category") if c in header), None)
        if name_column is None:
            raise DatasetError(f"class table {path}: has an 'id' column but no 'category' or 'name' column")
        for row_number, row in enumerate(csv.DictReader(lines, delimiter="\t"), start=2):
            try:
                names[int(row["id"])] = row[name_column]
            except (TypeError, ValueError) as exc:
                raise DatasetError(f"class table {path} line {row_number}: bad id {row.get('id')!r}") from exc
        return names
    for row_number, line in enumerate(lines, start=1):
        parts = line.split(None, 1)
        if len(parts) != 2 or not parts[0].lstrip("-").isdigit():
            raise DatasetError(f"class table {path} line {row_number}: expected 'id name', got {line!r}")
        names[int(parts[0])] = parts[1].strip()
    return names


class ScanNetSource(FileSequenceSource):
    plugin_name = "scannet"
    resize_color_to_depth = True

    def __init__(self, config: ScanNetConfig):
        super().__init__(config)
        self._class_names = self._load_class_table()

    def list_frames(self) -> list[FrameRecord]:
        for sub in ("color", "depth", "pose"):
            if not (self.root / sub).is_dir():
                raise DatasetError(f"scannet: missing folder {self.root / sub}")
        for name in ("intrinsic_depth.txt", "intrinsic_color.txt"):
            if not (self.root / "intrinsic" / name).is_file():
                raise DatasetError(f"scannet: missing intrinsics file {self.root / 'intrinsic' / name}")
        self._K = read_intrinsics(self.root / "intrinsic" / "intrinsic_depth.txt", 4, 4)[:3, :3].copy()
        numbers = sorted(int(p.stem) for p in (self.root / "depth").glob("*.png") if p.stem.isdigit())
        records, skipped = [], []
        for n in numbers:
            pose_path = self.root / "pose" / f"{n}.txt"
            T = read_matrix(pose_path, 4, 4)
            if not np.all(np.isfinite(T)):
                skipped.append(n)
                continue
            instance = self.root / "instance-filt" / f"{n}.png"
            label = self.root / "label-filt" / f"{n}.png"
            records.append(
                FrameRecord(
                    rgb_path=self.root / "color" / f"{n}.jpg",
                    depth_path=self.root / "depth" / f"{n}.png",
                    T_world_cam=check_pose(T, str(pose_path)),
                    timestamp=float(n),
                    instance_path=instance if instance.is_file() else None,
                    class_path=label if label.is_file() else None,
                )
            )
        if skipped:
            log.warning("scannet: skipped %d frames with non-finite poses (first: %s)", len(skipped), skipped[:5])
        return records

    def _load_class_table(self) -> dict[int, str]:
        if self.config.class_table is not None:
            path = Path(self.config.class_table).expanduser()
            if not path.is_file():
                raise DatasetError(f"scannet: class_table {path} does not exist")
            return read_class_table(path)
        tables = sorted(self.root.glob("*.tsv"))
        if len(tables) > 1:
            raise DatasetError(f"scannet: several class tables in {self.root} ({[t.name for t in tables]}); set dataset.class_table")
        if tables:
            return read_class_table(tables[0])
        if any(r.class_path is not None for r in self.records):
            log.warning("scannet: label-filt masks without a class table in %s; class names unknown", self.root)
        return {}

    @property
    def class_names(self) -> dict[int, str]:
        return dict(self._class_names)

    def intrinsics(self, depth_shape):
        return self._K


@hookimpl
def omnimap_dataset_sources():
    return [PluginSpec("scannet", ScanNetSource, ScanNetConfig, "ScanNet exported layout (color/, depth/, pose/)")]
