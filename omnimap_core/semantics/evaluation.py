"""Zero-shot semantic segmentation metrics (ConceptGraphs' protocol), and instance-level ones.

Class level: each map point (labelled voxel centre) takes the class whose text embedding is most similar to its
instance's codebook embedding; GT points take the prediction of their nearest map point (or a
``k``-NN majority vote, HOV-SG's variant); the confusion matrix over the evaluated classes gives
mIoU, fIoU (IoU weighted by GT frequency), mAcc (mean per-class recall) and fAcc (recall
weighted by frequency, i.e. overall accuracy).

Instance level (:func:`instance_metrics`, ScanNet's 3-D instance protocol on the GT surface
points): each seen GT point takes the instance of its nearest map point; a predicted instance is
the set of GT points that took it, a GT instance the seen points of one GT object; IoU between
them over those points. Per class, predictions (classified as above, ranked by credibility) are
matched greedily to unmatched GT instances of their class at IoU >= 0.25 / 0.5; AP is the area
under the precision-recall curve (all points, precision made monotone), averaged over the
evaluated classes with GT instances. Class-level mIoU cannot see merges: three chairs fused into
one instance cost nothing there, and AP counts them as one hit and two misses.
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
    credibility: np.ndarray | None = None,
) -> dict | None:
    """Foreground zero-shot segmentation of a map against a dataset's GT points.

    map_points [M, 3] with their instance ids [M] (only ``instance_ids`` count); instance
    embeddings [G, D] row-aligned with ``instance_ids``; ``gt`` a SceneGroundTruth; ``encode`` maps
    class names to embeddings. Every GT class except "unlabeled" is a candidate label; metrics
    cover the visible GT points of the classes not in ``exclude``. Where the GT has instance ids,
    ``result["instances"]`` holds :func:`instance_metrics`, predictions ranked by ``credibility``
    [G] (row-aligned with ``instance_ids``; None: all alike, in instance order).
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
    if not (gt.point_instance_ids > 0).any():
        result["instances"], result["instances_reason"] = None, "the dataset's GT points carry no instance ids"
    else:
        seen = gt.visible
        point_prediction = transfer_labels(map_points[keep], point_instances[keep], gt.surface_points[seen], k)
        class_ids = list(candidates)
        ids = [int(i) for i in instance_ids]
        confidence = np.ones(len(ids)) if credibility is None else np.asarray(credibility, np.float64)
        result["instances"] = instance_metrics(
            point_prediction, gt.point_instance_ids[seen],
            dict(zip(gt.point_instance_ids.tolist(), gt.point_class_ids.tolist())),
            {i: class_ids[label_of[i]] for i in ids}, dict(zip(ids, confidence.tolist())), evaluated, candidates)
        result["instances"]["confidence"] = "codebook credibility" if credibility is not None else "none (codebook without weights)"
    return result


#: a GT instance is owned by the prediction holding more than this share of its points; a
#: prediction owning two or more GT instances merged them
MERGE_SHARE = 0.5
#: a GT instance is split when two or more predictions each hold at least this share of its points
SPLIT_SHARE = 0.2
#: IoU thresholds of the reported APs
AP_THRESHOLDS = (0.25, 0.5)


def average_precision(hits: np.ndarray, num_gt: int) -> float:
    """AP of predictions in ranked order (``hits`` bool, true positives), against ``num_gt`` GT
    instances: the area under the precision-recall curve, with precision replaced by its maximum
    at any higher recall (PASCAL VOC's all-points rule)."""
    if num_gt == 0:
        raise ValueError("average_precision: no GT instances")
    if len(hits) == 0:
        return 0.0
    tp = np.cumsum(hits)
    precision = tp / np.arange(1, len(hits) + 1)
    recall = tp / num_gt
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    steps = np.diff(np.concatenate([[0.0], recall]))
    return float((envelope * steps).sum())


def instance_metrics(point_prediction: np.ndarray, point_gt_instance: np.ndarray, gt_class_of: dict[int, int],
                     predicted_class: dict[int, int], confidence: dict[int, float], evaluated: list[int],
                     class_names: dict[int, str]) -> dict:
    """AP@25 / AP@50 and merge / split counts (module docstring).

    ``point_prediction`` [N]: the predicted instance of each seen GT point (-1: none);
    ``point_gt_instance`` [N]: its GT instance (0: none); ``gt_class_of``: GT instance -> GT class;
    ``predicted_class`` / ``confidence``: predicted instance -> class, credibility; ``evaluated``:
    the classes scored (GT instances of other classes are neither matched nor counted, but their
    points still count in a prediction's size).
    """
    predictions = sorted(predicted_class)
    gts = sorted(g for g in np.unique(point_gt_instance).tolist() if g > 0 and gt_class_of.get(g) in evaluated)
    pred_index = {p: i for i, p in enumerate(predictions)}
    gt_index = {g: j for j, g in enumerate(gts)}
    inter = np.zeros((len(predictions), len(gts)))
    for p, g in zip(point_prediction.tolist(), point_gt_instance.tolist()):
        if p in pred_index and g in gt_index:
            inter[pred_index[p], gt_index[g]] += 1
    pred_size = np.array([(point_prediction == p).sum() for p in predictions], np.float64)
    gt_size = np.array([(point_gt_instance == g).sum() for g in gts], np.float64)
    iou = inter / np.maximum(pred_size[:, None] + gt_size[None, :] - inter, 1.0)
    result = {"gt_instances": len(gts), "predicted_instances": len(predictions)}
    for threshold in AP_THRESHOLDS:
        per_class = {}
        for c in evaluated:
            members = [j for j, g in enumerate(gts) if gt_class_of[g] == c]
            if not members:
                continue
            ranked = sorted((i for i, p in enumerate(predictions) if predicted_class[p] == c),
                            key=lambda i: -confidence[predictions[i]])
            free, hits = set(members), []
            for i in ranked:
                j = max(free, key=lambda j: iou[i, j], default=None)
                hit = j is not None and iou[i, j] >= threshold
                if hit:
                    free.remove(j)
                hits.append(hit)
            per_class[class_names[c]] = average_precision(np.array(hits, bool), len(members))
        key = f"AP{round(threshold * 100)}"
        result[key] = float(np.mean(list(per_class.values()))) if per_class else None
        result[f"per_class_{key}"] = per_class
    share = inter / np.maximum(gt_size[None, :], 1.0)
    owner = np.where(share.max(axis=0, initial=0) > MERGE_SHARE, share.argmax(axis=0) if len(predictions) else -1, -1)
    owned = np.bincount(owner[owner >= 0], minlength=len(predictions))
    result["merged_gt_instances"] = int(sum(owned[owner[j]] >= 2 for j in range(len(gts)) if owner[j] >= 0))
    result["merging_predictions"] = int((owned >= 2).sum())
    result["split_gt_instances"] = int(((share >= SPLIT_SHARE).sum(axis=0) >= 2).sum())
    best = iou.max(axis=0, initial=0.0)
    result["unmatched_gt_at_25"] = [{"gt_instance": g, "class": class_names[gt_class_of[g]], "best_iou": float(best[j])}
                                    for j, g in enumerate(gts) if best[j] < 0.25]
    return result
