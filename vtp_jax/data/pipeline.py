"""Synthetic dataset, deterministic fixed-shape batch iterator, real-detection samples.

``SyntheticDataset.sample(index)`` is a pure function of (seed, index) (see
``vtp_jax.data.synthetic`` for the sample schema). ``batch_iterator`` yields the
stacked batch of step s from sample indices ``start_index + s * B + b``: a run
resumed at step s passes ``start_index = s * B`` and sees exactly the batches it
would have seen. Samples can be produced ahead by a thread or process pool; the
order (and so the content) of the batches never depends on the workers.

Note: B batch, V views, P people (P_max), J joints, H W heatmap, X Y Z voxels.
"""

import concurrent.futures
import dataclasses
import multiprocessing
from collections.abc import Iterator, Sequence

import numpy as np

from vtp_jax.data import heatmaps as hm
from vtp_jax.data import synthetic
from vtp_jax.data.detector_noise import DetectorNoise
from vtp_jax.data.pose_bank import PoseBank
from vtp_jax.geometry.cameras import Camera
from vtp_jax.geometry.voxels import VoxelGrid


class PipelineError(ValueError):
    """Bad dataset or iterator parameters."""


@dataclasses.dataclass(frozen=True)
class SyntheticDataset:
    """Synthetic training scenes for one rig (cameras are a dataset constant).

    Attributes:
      bank: 3D pose source.
      cameras: V-stacked ``Camera``.
      scene_config: placement / augmentation preset (``synthetic.SHELF_SCENE``, ...).
      capture_grid: CPN capture grid.
      input_wh: (W_in, H_in) network input px.
      heatmap_wh: (W_hm, H_hm) heatmap px.
      max_people: P_max.
      noise: optional ``DetectorNoise`` (None: the reference's exact projections).
      seed: dataset seed.
      epoch_length: nominal samples per epoch (3000 in the reference).
      joint_layout: "coco17" (the bank's joints) or "panoptic15" (15 Panoptic joints,
        root = body centre); see ``synthetic.synthetic_sample``.
    """

    bank: PoseBank
    cameras: Camera
    scene_config: synthetic.SceneConfig
    capture_grid: VoxelGrid
    input_wh: tuple[int, int]
    heatmap_wh: tuple[int, int]
    max_people: int = 10
    noise: DetectorNoise | None = None
    seed: int = 0
    epoch_length: int = 3000
    joint_layout: str = "coco17"

    def __post_init__(self):
        if self.joint_layout not in synthetic.JOINT_LAYOUTS:
            raise PipelineError(f"SyntheticDataset.joint_layout must be one of "
                                f"{synthetic.JOINT_LAYOUTS}, got {self.joint_layout!r}")
        object.__setattr__(self, "input_wh", tuple(int(x) for x in self.input_wh))
        object.__setattr__(self, "heatmap_wh", tuple(int(x) for x in self.heatmap_wh))
        if len(self.input_wh) != 2 or len(self.heatmap_wh) != 2 or \
                min(self.input_wh + self.heatmap_wh) < 1:
            raise PipelineError(f"SyntheticDataset: input_wh and heatmap_wh must be (W, H) px, "
                                f"got {self.input_wh}, {self.heatmap_wh}")
        if self.max_people < self.scene_config.num_people[1]:
            raise PipelineError(f"SyntheticDataset.max_people={self.max_people} is below the "
                                f"scene preset's {self.scene_config.num_people[1]} people")
        if self.seed < 0:
            raise PipelineError(f"SyntheticDataset.seed must be >= 0, got {self.seed}")
        wh = np.asarray(self.cameras.image_wh)
        if wh.ndim != 2 or wh.shape[1] != 2 or np.any(wh <= 0):
            raise PipelineError(f"SyntheticDataset.cameras: expected V-stacked cameras with "
                                f"positive image_wh [V, 2], got {wh.tolist()}")

    @property
    def num_views(self) -> int:
        return int(np.asarray(self.cameras.image_wh).shape[0])

    def __len__(self) -> int:
        return self.epoch_length

    def sample(self, index: int) -> dict[str, np.ndarray]:
        """The sample at ``index`` (>= 0); identical on every call."""
        if index < 0:
            raise PipelineError(f"SyntheticDataset.sample: index must be >= 0, got {index}")
        return synthetic.synthetic_sample(
            self.seed, index, bank=self.bank, cameras=self.cameras, config=self.scene_config,
            capture_grid=self.capture_grid, input_wh=self.input_wh,
            heatmap_wh=self.heatmap_wh, max_people=self.max_people, noise=self.noise,
            joint_layout=self.joint_layout)


def stack_samples(samples: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stacks same-schema samples along a new leading B axis."""
    return {k: np.stack([s[k] for s in samples]) for k in samples[0]}


# Process workers get the dataset once (at fork / spawn), not with every task.
_WORKER_DATASET = None


def _init_worker(dataset):
    global _WORKER_DATASET
    _WORKER_DATASET = dataset


def _worker_batch(indices):
    return stack_samples([_WORKER_DATASET.sample(i) for i in indices])


def batch_iterator(dataset: SyntheticDataset, batch_size: int, start_index: int = 0,
                   num_workers: int = 0, *, num_batches: int | None = None,
                   prefetch: int = 2, use_processes: bool = False
                   ) -> Iterator[dict[str, np.ndarray]]:
    """Yields fixed-shape batches, deterministically.

    Batch k holds samples ``start_index + k * batch_size + b`` for b < batch_size;
    resume at step s with ``start_index = s * batch_size``.

    Args:
      dataset: the sample source.
      batch_size: B >= 1.
      start_index: index of the first sample (>= 0).
      num_workers: 0: samples are made in the calling thread; N > 0: N worker
        threads (or processes) make samples ahead.
      num_batches: stop after this many batches (None: infinite).
      prefetch: batches kept in flight per worker when ``num_workers`` > 0.
      use_processes: use a spawned process pool (one task per batch) instead of
        threads; worth it only when samples are slow, as each batch is pickled back.

    Yields:
      dict of stacked arrays, e.g. heatmaps [B, V, J, H, W], cpn_target [B, X, Y, Z].
    """
    if batch_size < 1 or start_index < 0 or num_workers < 0 or prefetch < 1:
        raise PipelineError(f"batch_iterator: expected batch_size >= 1, start_index >= 0, "
                            f"num_workers >= 0, prefetch >= 1; got {batch_size}, "
                            f"{start_index}, {num_workers}, {prefetch}")

    def indices(k):
        first = start_index + k * batch_size
        return range(first, first + batch_size)

    steps = iter(range(num_batches)) if num_batches is not None else _count()
    if num_workers == 0:
        for k in steps:
            yield stack_samples([dataset.sample(i) for i in indices(k)])
        return

    if use_processes:
        # "spawn": forking a process that runs JAX threads can deadlock the child.
        context = multiprocessing.get_context("spawn")
        pool = concurrent.futures.ProcessPoolExecutor(
            num_workers, mp_context=context, initializer=_init_worker, initargs=(dataset,))
        submit = lambda k: pool.submit(_worker_batch, list(indices(k)))  # noqa: E731
    else:
        pool = concurrent.futures.ThreadPoolExecutor(num_workers)
        submit = lambda k: [pool.submit(dataset.sample, i) for i in indices(k)]  # noqa: E731
    pending = []
    try:
        for k in steps:
            pending.append(submit(k))
            if len(pending) <= prefetch * num_workers:
                # Fill the pipeline before handing out the first batch.
                continue
            yield _collect(pending.pop(0))
        while pending:
            yield _collect(pending.pop(0))
    finally:
        for item in pending:
            for f in (item if isinstance(item, list) else [item]):
                f.cancel()
        pool.shutdown(wait=True, cancel_futures=True)


def _count():
    k = 0
    while True:
        yield k
        k += 1


def _collect(item):
    if isinstance(item, list):
        return stack_samples([f.result() for f in item])
    return item.result()


def render_real_sample(detections: Sequence, cameras: Camera, input_wh, heatmap_wh, *,
                       use_score: bool) -> dict[str, np.ndarray]:
    """Input heatmaps of one real frame from per-view 2D detections (no targets).

    Args:
      detections: a ``detections.FrameDetections`` (e.g. from
        ``shelf_campus.read_detections``), or a length-V sequence whose entry v is
        [P_v, J, 3] (u, v, score) in original-image px of view v (an empty list or
        [0, J, 3] for no person).
      cameras: V-stacked ``Camera`` (image sizes).
      input_wh: (W_in, H_in) network input px; heatmap_wh: (W_hm, H_hm) px.
      use_score: amplitude = score (Shelf) or 1.0 (Campus).

    Returns:
      {"heatmaps": [V, J, H, W] float32}, the same key and layout as synthetic samples.

    References: PROTOCOLS.md 1.7, 4 "Real test heatmaps".
    """
    if hasattr(detections, "views"):  # FrameDetections: drop the padding rows.
        detections = detections.views()
    wh = np.asarray(cameras.image_wh, np.float64).reshape(-1, 2)
    if len(detections) != wh.shape[0]:
        raise PipelineError(f"render_real_sample: {len(detections)} detection lists for "
                            f"{wh.shape[0]} cameras")
    views = []
    num_joints = None
    for v, det in enumerate(detections):
        det = np.asarray(det, np.float64)
        if det.size == 0:
            views.append(None)
            continue
        if det.ndim != 3 or det.shape[-1] != 3:
            raise PipelineError(f"render_real_sample: view {v} detections must be [P, J, 3] "
                                f"(u, v, score), got shape {det.shape}")
        num_joints = det.shape[1]
        views.append(hm.render_detection_heatmaps(det, wh[v], input_wh, heatmap_wh,
                                                  use_score=use_score))
    num_joints = num_joints or 17
    empty = np.zeros((num_joints, int(heatmap_wh[1]), int(heatmap_wh[0])), np.float32)
    return {"heatmaps": np.stack([empty if x is None else x for x in views])}
