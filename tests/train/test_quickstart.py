"""The README's main job, `python -m trellis2.train +experiment=quickstart`, at its default seed: the
reconstructions reach its documented structure IoU, the distances of the reconstruction and of the O-Voxel
round trip are both measured, and the run names its picture."""

from __future__ import annotations

from pathlib import Path

import pytest
from PIL import Image

from trellis2.callbacks.image_log import CAPTION_HEIGHT
from trellis2.train.config import compose_config
from trellis2.train.run import summary_line, train

IOU_BOUND = 0.9  # README: the quickstart's structure IoU


@pytest.mark.slow
@pytest.mark.timeout(1800)  # ~4 minutes on two idle cores; the suite runs it beside another test file
def test_quickstart_reaches_its_structure_iou_at_the_default_seed(tmp_path):
    cfg = compose_config(["+experiment=quickstart", f"paths.data_dir={tmp_path / 'data'}",
                          "trainer.enable_progress_bar=false"], output_dir=tmp_path / "run")
    summary = train(cfg)
    metrics = summary["metrics"]
    line = summary_line(summary, keys=list(cfg.summary_metrics))
    print(line)
    assert summary["status"] == "finished" and summary["global_step"] == cfg.trainer.max_steps
    assert metrics["val/structure_iou"] >= IOU_BOUND, line
    # the round trip is the floor: the representation's own loss at this resolution, far below a voxel
    assert 0 < metrics["val/roundtrip_distance_voxels"] < metrics["val/recon_distance_voxels"] < 0.5, line
    picture = Path(summary["reconstruction_image"])
    assert picture.is_file() and f"picture {picture}" in line
    # 4 views a row; per sample the reconstruction above the truth, each row captioned; 2 samples
    assert Image.open(picture).size == (4 * 256, 2 * 2 * (256 + CAPTION_HEIGHT))
