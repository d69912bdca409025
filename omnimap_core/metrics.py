"""Geometry metrics (the NICE-SLAM / OmniMap mesh protocol).

With P the points sampled on the predicted mesh and G the GT surface points seen by the cameras:

* accuracy (m): mean over p in P of the distance from p to the GT surface (the exact GT mesh
  where the dataset has one, else the nearest point of G);
* completion (m): mean over g in G of the distance from g to the predicted mesh surface;
* completion ratio: fraction of G within ``threshold`` of the predicted surface (= recall);
* precision: fraction of P within ``threshold`` of the GT surface;
* F-score: 2 precision recall / (precision + recall).

Point-to-surface distances are exact (Open3D RaycastingScene.compute_distance), so the sampling
density of G does not bias them.
"""

from __future__ import annotations

import numpy as np
import trimesh


def evaluate_mesh(mesh: trimesh.Trimesh, gt, eval_config) -> dict:
    """:func:`mesh_metrics` of ``mesh`` against a SceneGroundTruth's visible points, with the run's
    ``eval`` settings (threshold, samples, seed); the GT mesh is used for accuracy where it exists."""
    return mesh_metrics(mesh, gt.surface_points[gt.visible], threshold=eval_config.f_score_threshold,
                        gt_vertices=gt.surface_vertices, gt_faces=gt.surface_faces,
                        samples=eval_config.mesh_samples, seed=eval_config.seed)


def distances_to_surface(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """float64 [N] exact distance from each point to the triangle mesh (vertices, faces)."""
    import open3d as o3d  # only where a mesh is evaluated: the torch_tsdf backend maps without Open3D

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(faces, np.uint32)),
    )
    return scene.compute_distance(o3d.core.Tensor(np.ascontiguousarray(points, np.float32))).numpy().astype(np.float64)


def distances_to_points(points: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """float64 [N] distance from each point to its nearest target point."""
    import open3d as o3d

    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(targets, np.float64)))
    return np.asarray(source.compute_point_cloud_distance(target), np.float64)


def mesh_metrics(
    mesh: trimesh.Trimesh,
    gt_points: np.ndarray,
    threshold: float = 0.05,
    gt_vertices: np.ndarray | None = None,
    gt_faces: np.ndarray | None = None,
    samples: int = 200_000,
    seed: int = 0,
) -> dict[str, float]:
    """Accuracy / completion in cm, ratios in [0, 1], against visible GT points ``gt_points``."""
    if len(mesh.faces) == 0:
        return {"accuracy_cm": float("inf"), "completion_cm": float("inf"), "completion_ratio": 0.0,
                "precision": 0.0, "f_score": 0.0, "threshold_cm": threshold * 100, "gt_points": len(gt_points)}
    predicted, _ = trimesh.sample.sample_surface(mesh, samples, seed=seed)
    if gt_vertices is not None and gt_faces is not None:
        to_gt = distances_to_surface(predicted, gt_vertices, gt_faces)
    else:
        to_gt = distances_to_points(predicted, gt_points)
    to_pred = distances_to_surface(gt_points, mesh.vertices, mesh.faces)
    precision = float(np.mean(to_gt < threshold))
    recall = float(np.mean(to_pred < threshold))
    f_score = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return {
        "accuracy_cm": float(to_gt.mean() * 100),
        "completion_cm": float(to_pred.mean() * 100),
        "completion_ratio": recall,
        "precision": precision,
        "f_score": f_score,
        "threshold_cm": threshold * 100,
        "gt_points": int(len(gt_points)),
    }
