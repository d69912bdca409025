"""Zero-shot semantic segmentation metrics (ConceptGraphs' protocol).

Each map point (labelled voxel centre) takes the class whose text embedding is most similar to its
instance's codebook embedding; GT points take the prediction of their nearest map point (or a
``k``-NN majority vote, HOV-SG's variant); the confusion matrix over the evaluated classes gives
mIoU, fIoU (IoU weighted by GT frequency), mAcc (mean per-class recall) and fAcc (recall
weighted by frequency, i.e. overall accuracy).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def classify_instances(instance_embeddings: np.ndarray, class_embeddings: np.ndarray) -> np.ndarray:
    """Index of the most similar class for each instance: cosine of [G, D] vs [C, D] -> [G]."""
    a = instance_embeddings / np.linalg.norm(instance_embeddings, axis=1, keepdims=True).clip(min=1e-12)
    b = class_embeddings / np.linalg.norm(class_embeddings, axis=1, keepdims=True).clip(min=1e-12)
    return np.argmax(a @ b.T, axis=1)


def transfer_labels(map_points: np.ndarray, map_labels: np.ndarray, gt_points: np.ndarray, k: int = 1) -> np.ndarray:
    """Label of each GT point from its nearest map point (k = 1) or the majority of its k nearest."""
    if len(map_points) == 0:
        return np.full(len(gt_points), -1, np.int64)
    _, index = cKDTree(map_points).query(gt_points, k=k)
    if k == 1:
        return map_labels[index]
    votes = map_labels[index]  # [N, k]
    return np.array([np.bincount(v[v >= 0]).argmax() if (v >= 0).any() else -1 for v in votes])


def confusion_matrix(gt: np.ndarray, predicted: np.ndarray, num_classes: int) -> np.ndarray:
    """[C, C] counts, rows = GT class, columns = predicted class; predictions outside 0..C-1 count in no column."""
    valid = (predicted >= 0) & (predicted < num_classes)
    matrix = np.zeros((num_classes, num_classes), np.int64)
    np.add.at(matrix, (gt[valid], predicted[valid]), 1)
    return matrix


def segmentation_metrics(confusion: np.ndarray, gt_counts: np.ndarray | None = None) -> dict[str, float]:
    """mIoU, fIoU, mAcc, fAcc over the classes present in the GT (rows with points).

    ``gt_counts`` [C]: GT points per class including those with no valid prediction (which count as
    false negatives); defaults to the row sums.
    """
    tp = np.diag(confusion).astype(np.float64)
    support = confusion.sum(axis=1).astype(np.float64) if gt_counts is None else gt_counts.astype(np.float64)
    predicted = confusion.sum(axis=0).astype(np.float64)
    present = support > 0
    iou = tp[present] / (support[present] + predicted[present] - tp[present])
    acc = tp[present] / support[present]
    freq = support[present] / support[present].sum()
    return {"mIoU": float(iou.mean()), "fIoU": float((freq * iou).sum()),
            "mAcc": float(acc.mean()), "fAcc": float((freq * acc).sum()), "classes": int(present.sum())}


def semantic_metrics(
    map_points: np.ndarray,
    point_instances: np.ndarray,
    instance_ids: np.ndarray,
    instance_embeddings: np.ndarray,
    gt,
    encode,
    exclude: list[str],
    k: int = 1,
) -> dict | None:
    """Foreground zero-shot segmentation of a map against a dataset's GT points.

    map_points [M, 3] with their instance ids [M] (only ``instance_ids`` count); instance
    embeddings [G, D] row-aligned with ``instance_ids``; ``gt`` a SceneGroundTruth; ``encode`` maps
    class names to embeddings. Every GT class except "unlabeled" is a candidate label; metrics
    cover the visible GT points of the classes not in ``exclude``.
    """
    if gt is None or not gt.class_names:
        return None
    candidates = {cid: name for cid, name in sorted(gt.class_names.items()) if name != "unlabeled"}
    names = list(candidates.values())
    column = {cid: i for i, cid in enumerate(candidates)}
    evaluated = [cid for cid, name in candidates.items() if name not in exclude]
    label_of = np.full(int(max(instance_ids.max(initial=0), point_instances.max(initial=0))) + 2, -1, np.int64)
    if len(instance_ids):
        label_of[instance_ids] = classify_instances(np.asarray(instance_embeddings, np.float64), encode(names))
    keep = point_instances >= 0
    points = gt.visible & np.isin(gt.point_class_ids, evaluated)
    predicted = transfer_labels(map_points[keep], label_of[point_instances[keep]], gt.surface_points[points], k)
    truth = np.array([column[c] for c in gt.point_class_ids[points]], np.int64)
    support = np.bincount(truth, minlength=len(names))
    confusion = confusion_matrix(truth, predicted, len(names))
    result = segmentation_metrics(confusion, support)
    tp, pred = np.diag(confusion), confusion.sum(axis=0)
    result["per_class_iou"] = {names[column[c]]: float(tp[column[c]] / max(support[column[c]] + pred[column[c]] - tp[column[c]], 1))
                               for c in evaluated if support[column[c]] > 0}
    result["evaluated_classes"] = [candidates[c] for c in evaluated]
    result["instances_exported"] = int(len(instance_ids))
    return result
