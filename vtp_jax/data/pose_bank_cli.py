"""Builds a pose bank from every mocap source in a folder (and optionally Panoptic sequences).

Usage:
  python -m vtp_jax.data.pose_bank_cli build --mocap-dir ../shared/data/mocap \\
      [--panoptic ../shared/data/panoptic] [--min-dist-mm 50] --out bank.npz \\
      [--plot summary.png]

Walks ``--mocap-dir`` recursively: every ``*.bvh`` (layout detected from its joint names) and
every ``*.amc`` with the ``*.asf`` of its folder. ``--panoptic`` is a sequence folder or a
folder of sequence folders (each holding ``hdPose3d_stage1_coco19/``). Prints the pose count
per source kind and percentiles of the head-top height, and writes a histogram with --plot.
"""

import argparse
import collections
import pathlib
import sys
import time

import numpy as np

from vtp_jax.data import pose_sources
from vtp_jax.data.mocap import asf_amc
from vtp_jax.data.mocap import bvh
from vtp_jax.data.mocap import layouts
from vtp_jax.data.pose_bank import PoseBank


def collect_mocap(mocap_dir, min_dist_mm: float = pose_sources.DEFAULT_MIN_DIST_MM,
                  log=print) -> list[tuple[str, PoseBank]]:
    """(kind, bank) for every BVH and ASF/AMC clip under ``mocap_dir`` (sorted paths).

    ``kind`` is the layout name; sources are stored relative to ``mocap_dir``.
    """
    root = pathlib.Path(mocap_dir)
    out = []
    for path in sorted(root.rglob("*.bvh")):
        clip = bvh.load_bvh(path)
        layout = layouts.detect_layout(clip.names, source=str(path))
        bank = pose_sources.bank_from_bvh(clip, layout, min_dist_mm=min_dist_mm,
                                          source=str(path.relative_to(root)))
        out.append((layout.name, bank))
        log(f"  {layout.name:16s} {len(bank):6d}  {path.relative_to(root)}")
    for asf_path in sorted(root.rglob("*.asf")):
        skeleton = asf_amc.load_asf(asf_path)
        for amc_path in sorted(asf_path.parent.glob("*.amc")):
            bank = pose_sources.bank_from_asf_amc(skeleton, amc_path, min_dist_mm=min_dist_mm,
                                                  source=str(amc_path.relative_to(root)))
            out.append((layouts.CMU_ASF.name, bank))
            log(f"  {layouts.CMU_ASF.name:16s} {len(bank):6d}  {amc_path.relative_to(root)}")
    return out


def collect_panoptic(panoptic_dir, min_dist_mm: float = pose_sources.DEFAULT_MIN_DIST_MM,
                     log=print) -> list[tuple[str, PoseBank]]:
    """(``"panoptic"``, bank) per sequence folder under (or equal to) ``panoptic_dir``."""
    root = pathlib.Path(panoptic_dir)
    seqs = ([root] if (root / "hdPose3d_stage1_coco19").is_dir() else
            sorted(p for p in root.iterdir() if (p / "hdPose3d_stage1_coco19").is_dir()))
    if not seqs:
        raise pose_sources.PoseSourceError(f"{root}: no folder with hdPose3d_stage1_coco19/")
    out = []
    for seq in seqs:
        bank = pose_sources.bank_from_panoptic(seq, min_dist_mm=min_dist_mm, source=seq.name)
        out.append(("panoptic", bank))
        log(f"  {'panoptic':16s} {len(bank):6d}  {seq.name}")
    return out


def head_top_mm(poses_mm: np.ndarray) -> np.ndarray:
    """[N] height of the head top: nose z + 110 mm (see mocap.layouts), at least the max z."""
    return np.maximum(poses_mm[:, 0, 2] + 110.0, poses_mm[..., 2].max(axis=1))


def summarise(kinds, banks, log=print) -> dict:
    """Prints count and head-top percentiles per kind; returns {kind: heights [N]}."""
    heights = collections.defaultdict(list)
    for kind, bank in zip(kinds, banks):
        heights[kind].append(head_top_mm(bank.poses_mm))
    heights = {k: np.concatenate(v) for k, v in heights.items()}
    heights["all"] = np.concatenate(list(heights.values()))
    log(f"{'source':16s} {'clips':>5s} {'poses':>7s}   head-top height mm p5 / p25 / p50 / "
        "p75 / p95")
    clip_counts = collections.Counter(kinds)
    clip_counts["all"] = len(kinds)
    for kind, h in heights.items():
        pct = " / ".join(f"{v:5.0f}" for v in np.percentile(h, [5, 25, 50, 75, 95]))
        log(f"{kind:16s} {clip_counts[kind]:5d} {len(h):7d}   {pct}")
    return heights


def plot_heights(heights: dict, path) -> None:
    """Writes a histogram of head-top heights per source kind."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    bins = np.linspace(0, 2200, 45)
    kinds = [k for k in heights if k != "all"]
    ax.hist([heights[k] for k in kinds], bins=bins, stacked=True,
            label=[f"{k} ({len(heights[k])})" for k in kinds])
    ax.set_xlabel("head-top height above floor (mm)")
    ax.set_ylabel("poses")
    ax.set_title(f"pose bank: {len(heights['all'])} poses")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def build(args) -> PoseBank:
    start = time.time()
    items = collect_mocap(args.mocap_dir, args.min_dist_mm)
    if args.panoptic:
        items += collect_panoptic(args.panoptic, args.min_dist_mm)
    if not items:
        raise SystemExit(f"no mocap clips found under {args.mocap_dir}")
    kinds, banks = zip(*items)
    bank = PoseBank.concatenate(banks)
    bank.save(args.out)
    print(f"wrote {len(bank)} poses from {len(banks)} clips to {args.out} "
          f"({time.time() - start:.1f} s)")
    heights = summarise(kinds, banks)
    if args.plot:
        plot_heights(heights, args.plot)
        print(f"wrote {args.plot}")
    return bank


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m vtp_jax.data.pose_bank_cli",
                                     description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("build", help="build a pose bank .npz from mocap folders")
    p.add_argument("--mocap-dir", required=True, help="folder walked for *.bvh and *.asf/*.amc")
    p.add_argument("--panoptic", default=None, help="Panoptic sequence folder(s)")
    p.add_argument("--min-dist-mm", type=float, default=pose_sources.DEFAULT_MIN_DIST_MM,
                   help="near-duplicate threshold (mm, max joint distance, root-centred)")
    p.add_argument("--out", required=True, help="output .npz")
    p.add_argument("--plot", default=None, help="optional histogram PNG")
    args = parser.parse_args(argv)
    if args.command == "build":
        build(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
