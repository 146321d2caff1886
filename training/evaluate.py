"""The torch reference pipeline, per frame: APR estimate, then PAE-based RPR refinement.

``localize_frames`` is the pipeline a bundle must reproduce: the APR estimates the pose and the
scene (argmax, ground truth hidden); the query's image latents (the APR's in "shared" mode, the
RPR's own MS-Transformer in "paper" mode) are computed once (the reference recomputes them every
iteration; in eval mode that gives the same numbers) and each iteration applies one ``refine_step``
from the current estimate, as the reference's test loop does. With a pose database (the training
labels) it also runs the paper's Table 3 variant: the refinement starts from the training pose
nearest the APR estimate (``retrieve_nearest``) instead of the estimate itself. Scores come from
``larpose.metrics`` (median errors per scene, mean of medians, recalls).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from tqdm import tqdm

from larpose.data.scene_list import SceneList
from larpose.metrics import pose_errors, summarize_by_scene
from larpose.pose import query_from_relative
from models import pose_torch
from models.ms_transformer import MSTransformer
from models.pae_rpr import PAERPR
from models.pose_autoencoder import PoseAutoEncoder
from training import distributed
from training.apr_cache import MEMORY_KEY
from training.datasets import FrameImages, Split, inference_batches


Evidence = tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]
"""What the refiner reads of a query image: z_x (B, d), z_q (B, d), memory (B, M, d) or None."""


@torch.no_grad()
def query_latents(apr: MSTransformer, rpr: PAERPR, img_b3hw: torch.Tensor, scene_b: torch.Tensor) -> Evidence:
    """The refiner's image evidence of the query in scene_b: the APR's own latents ("shared"; and
    its image tokens, "tokens") or the RPR's fine-tuned MS-Transformer's latents ("paper")."""
    if rpr.config.visual_encoder == "paper":
        return (*rpr.encode_image(img_b3hw, scene_b), None)
    latents = apr.encode(img_b3hw)
    out = apr.decode(latents, scene_b)
    return out.latent_x, out.latent_q, latents.memory if rpr.config.uses_memory else None


@torch.no_grad()
def refine_iterations(rpr: PAERPR, evidence: Evidence, start_b7: torch.Tensor,
                      scene_b: torch.Tensor, iterations: int) -> list[torch.Tensor]:
    """[pose after 1, ..., after `iterations` refine_steps from start_b7], each (B, 7) unit q
    (refine_step normalises the q it is given)."""
    pose = start_b7
    poses = []
    for _ in range(iterations):
        pose = rpr.refine_step(evidence[0], evidence[1], pose, scene_b, evidence[2])
        poses.append(pose)
    return poses


@torch.no_grad()
def _localize_batch(apr: MSTransformer, rpr: PAERPR | None, img_b3hw: torch.Tensor, iterations: int):
    """localize_batch plus the query latents it refined with (None without refinement)."""
    out = apr(img_b3hw)
    scene = out.scene
    pose = pose_torch.normalize_pose(out.pose)
    if rpr is None or iterations == 0:
        return [pose], scene, None
    latents = query_latents(apr, rpr, img_b3hw, scene)
    return [pose] + refine_iterations(rpr, latents, pose, scene, iterations), scene, latents


def localize_batch(apr: MSTransformer, rpr: PAERPR | None, img_b3hw: torch.Tensor,
                   iterations: int) -> tuple[list[torch.Tensor], torch.Tensor]:
    """([APR pose, after 1 refinement, ..., after `iterations`] each (B, 7) unit q, scene (B,) int64)."""
    poses, scene, _ = _localize_batch(apr, rpr, img_b3hw, iterations)
    return poses, scene


NEAREST_ROW = "nearest_row"
"""Key of localize_frames' output holding the database row each nearest-pose refinement started from."""
NON_POSE_KEYS = ("scene", NEAREST_ROW)


def uses_cached_apr(rpr: PAERPR | None, apr_outputs: dict[str, np.ndarray] | None) -> bool:
    """Whether localize_frames can take the APR's part from `apr_outputs` alone: with no RPR or one
    reading the APR ("shared", "tokens" with the memory cached), the APR's estimate, scene, that
    scene's latents (and image tokens) are all the refinement needs."""
    if apr_outputs is None or rpr is None:
        return apr_outputs is not None
    if rpr.config.uses_memory:
        return MEMORY_KEY in apr_outputs
    return rpr.config.visual_encoder == "shared"


def _cached_batch(rpr: PAERPR | None, apr_outputs: dict[str, np.ndarray], rows: np.ndarray, iterations: int):
    """_localize_batch from the frozen APR's cached outputs of these frames (no image is read)."""
    scene = torch.from_numpy(apr_outputs["scene_pred"][rows])
    pose = pose_torch.normalize_pose(torch.from_numpy(apr_outputs["pose_pred"][rows]))
    if rpr is None or iterations == 0:
        return [pose], scene, None
    memory = torch.from_numpy(apr_outputs[MEMORY_KEY][rows]).float() if rpr.config.uses_memory else None
    latents = (torch.from_numpy(apr_outputs["z_x_pred"][rows]), torch.from_numpy(apr_outputs["z_q_pred"][rows]), memory)
    return [pose] + refine_iterations(rpr, latents, pose, scene, iterations), scene, latents


def localize_frames(apr: MSTransformer, rpr: PAERPR | None, images: FrameImages, rows: np.ndarray,
                    iterations: int, batch_size: int, desc: str = "localize", *,
                    nearest_db: Split | None = None,
                    apr_outputs: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Per-frame estimates of the frames `rows`: {"apr": (N, 7), "refined_1": ..., "scene": (N,)}.

    With `nearest_db` (and an RPR), also "nearest" (N, 7), the database pose nearest each APR
    estimate within its estimated scene, "nearest_refined_1".. (refinements started from it) and
    "nearest_row" (N,) its row in `nearest_db`. `apr_outputs`: the frozen APR's cached outputs over
    all frames of `images` (training.apr_cache); where ``uses_cached_apr``, no image is decoded and
    the APR does not run (the same numbers: the cache holds its test-transform outputs). Models are
    put in eval mode. Poses are float64 [t, unit q w >= 0]."""
    apr.eval()
    if rpr is not None:
        rpr.eval()
    steps = iterations if rpr is not None else 0
    names = ["apr"] + [f"refined_{i}" for i in range(1, steps + 1)]
    nearest_names = ["nearest"] + [f"nearest_refined_{i}" for i in range(1, steps + 1)]
    with_nearest = nearest_db is not None and steps > 0
    keys = names + (nearest_names + [NEAREST_ROW] if with_nearest else []) + ["scene"]
    chunks: dict[str, list[np.ndarray]] = {n: [] for n in keys}
    cached = uses_cached_apr(rpr, apr_outputs)
    for batch in tqdm(inference_batches(len(rows), batch_size), desc=desc, unit="batch", leave=False,
                      disable=not distributed.is_primary()):
        if cached:
            poses, scene, latents = _cached_batch(rpr, apr_outputs, rows[batch], steps)
        else:
            poses, scene, latents = _localize_batch(apr, rpr, images.test_batch(rows[batch]), steps)
        for name, pose in zip(names, poses):
            chunks[name].append(pose.double().numpy())
        chunks["scene"].append(scene.numpy())
        if with_nearest:
            db_rows = retrieve_nearest(poses[0].double().numpy(), scene.numpy(), nearest_db)
            start = torch.from_numpy(nearest_db.poses[db_rows])
            chain = [pose_torch.normalize_pose(start)] + refine_iterations(rpr, latents, start, scene, steps)
            for name, pose in zip(nearest_names, chain):
                chunks[name].append(pose.double().numpy())
            chunks[NEAREST_ROW].append(db_rows)
    return {k: np.concatenate(v) if v else np.zeros((0, 7)) for k, v in chunks.items()}


def score(estimates: dict[str, np.ndarray], split: Split, scene_list: SceneList) -> dict[str, dict]:
    """{method: summarize_by_scene(...) + "scene_accuracy"} against the split's ground truth."""
    out = {}
    for name, pose in estimates.items():
        if name in NON_POSE_KEYS:
            continue
        pos, rot = pose_errors(pose[:, :3], pose[:, 3:], split.labels.t, split.labels.q)
        out[name] = summarize_by_scene(split.labels.scene, pos, rot, scene_order=scene_list.names)
    if "scene" in estimates:
        accuracy = float(np.mean(estimates["scene"] == split.scene_ids))
        for summary in out.values():
            summary["scene_accuracy"] = accuracy
    return out


def headline(metrics: dict[str, dict]) -> dict[str, tuple[float, float]]:
    """{method: (mean of median position errors m, of median orientation errors deg)}."""
    return {k: (v["mean_of_medians"]["position_m"], v["mean_of_medians"]["orientation_deg"]) for k, v in metrics.items()}


@torch.no_grad()
def evaluate_pae(apr: MSTransformer, pae: PoseAutoEncoder, latents: dict[str, np.ndarray], split: Split,
                 scene_list: SceneList, batch_size: int = 256) -> dict[str, dict]:
    """How well the PAE stands in for the APR on frames whose APR outputs are cached in `latents`
    (see train_pae.apr_latents): the reference's test (APR estimate and argmax scene -> PAE -> APR
    heads) and the ground-truth reading (GT pose and scene -> PAE -> heads), each scored against
    the ground truth, plus the mean squared latent distance of both to the APR's own latents. The
    estimate's quaternion is normalised first, as the refiner reads it (the reference passes the raw
    one, which a PAE distilled from unit ground-truth quaternions decodes tens of degrees off)."""
    pae.eval()
    est = pose_torch.normalize_pose(torch.from_numpy(latents["pose_pred"]))
    scene_pred = torch.from_numpy(latents["scene_pred"])
    gt = torch.from_numpy(split.poses)
    scene_gt = torch.from_numpy(split.scene_ids)
    decoded: dict[str, list[np.ndarray]] = {"pae_from_apr_estimate": [], "pae_from_ground_truth": []}
    mse = {"pae_from_apr_estimate": 0.0, "pae_from_ground_truth": 0.0}
    targets = {"pae_from_apr_estimate": ("z_x_pred", "z_q_pred"), "pae_from_ground_truth": ("z_x_gt", "z_q_gt")}
    for rows in inference_batches(len(split), batch_size):
        for name, (pose, scene) in (("pae_from_apr_estimate", (est[rows], scene_pred[rows])),
                                    ("pae_from_ground_truth", (gt[rows], scene_gt[rows]))):
            z_x, z_q = pae(pose, scene)
            decoded[name].append(pose_torch.normalize_pose(apr.forward_heads(z_x, z_q)).double().numpy())
            tx, tq = (torch.from_numpy(latents[k][rows]) for k in targets[name])
            mse[name] += float(((z_x - tx) ** 2).sum() + ((z_q - tq) ** 2).sum())
    metrics = score({k: np.concatenate(v) for k, v in decoded.items()}, split, scene_list)
    d_model = latents["z_x_gt"].shape[1]
    for name in metrics:
        metrics[name]["latent_mse"] = mse[name] / (2 * len(split) * d_model)
    return metrics


def retrieve_nearest(pose_est_n7: np.ndarray, scene_est: np.ndarray, train: Split) -> np.ndarray:
    """(N,) train rows nearest each estimate within its estimated scene, by the reference's distance:
    ||dt|| / max ||dt|| + ||dq|| / max ||dq|| over that scene's training poses."""
    rows = np.empty(len(pose_est_n7), dtype=np.int64)
    for i, (pose, scene) in enumerate(zip(pose_est_n7, scene_est)):
        candidates = np.flatnonzero(train.scene_ids == scene)
        if len(candidates) == 0:
            candidates = np.arange(len(train))
        ref = train.poses[candidates].astype(np.float64)
        dist_t = np.linalg.norm(ref[:, :3] - pose[:3], axis=1)
        dist_q = np.linalg.norm(ref[:, 3:] - pose[3:], axis=1)
        total = dist_t / max(dist_t.max(), 1e-12) + dist_q / max(dist_q.max(), 1e-12)
        rows[i] = candidates[int(np.argmin(total))]
    return rows


RelativeFn = Callable[[torch.Tensor, np.ndarray, np.ndarray], torch.Tensor]
"""(query images (B,3,H,W), reference train rows (B,), reference scenes (B,)) -> rel query -> reference (B, 7)."""


@torch.no_grad()
def evaluate_retrieval_rpr(apr_estimates: dict[str, np.ndarray], relative: RelativeFn, images: FrameImages,
                           rows: np.ndarray, train: Split, batch_size: int, desc: str) -> np.ndarray:
    """A baseline RPR at test time (reference ``main_rpr.py``): the training frame whose pose is
    nearest the APR estimate is the reference; the regressed relative pose is applied once.
    Returns the query poses (N, 7)."""
    reference_rows = retrieve_nearest(apr_estimates["apr"], apr_estimates["scene"], train)
    out = []
    for batch in tqdm(inference_batches(len(rows), batch_size), desc=desc, unit="batch", leave=False,
                      disable=not distributed.is_primary()):
        ref = reference_rows[batch]
        rel = relative(images.test_batch(rows[batch]), ref, train.scene_ids[ref]).double().numpy()
        out.append(query_from_relative(train.poses[ref].astype(np.float64), rel))
    return np.concatenate(out)
