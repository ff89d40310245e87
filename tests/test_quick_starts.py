"""The README's evaluation and export quick starts, run as the README writes them (its /tmp/occmae/ folder moved into
the test's own), so that they cannot rot: what they print and write is what a new user gets."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def quick_start(title: str) -> list[str]:
    """The command lines of the README's bash block that follows the paragraph starting with ``**title**``."""
    text = (ROOT / "README.md").read_text()
    block = re.search(r"\*\*" + re.escape(title) + r"\*\*.*?```bash\n(.*?)```", text, re.S)
    assert block, f"README: no bash block after **{title}**"
    return [re.sub(r"\s+#.*$", "", line).strip() for line in block.group(1).splitlines() if line.strip()]


def run_as_written(lines: list[str], tmp_path: Path) -> list[subprocess.CompletedProcess]:
    """Each line from a folder that holds what the README's lines name: .venv (this interpreter's environment) and
    occmae_ros (the bundled checkpoint); /tmp/occmae/ becomes a folder of ``tmp_path``."""
    here = tmp_path / "cwd"
    here.mkdir(exist_ok=True)
    for name, target in ((".venv", Path(sys.prefix)), ("occmae_ros", ROOT / "occmae_ros")):
        if not (here / name).exists():
            (here / name).symlink_to(target)
    out = []
    for line in lines:
        assert "/tmp/" not in line.replace("/tmp/occmae/", ""), f"README writes outside /tmp/occmae/: {line}"
        res = subprocess.run(line.replace("/tmp/occmae/", f"{tmp_path}/occmae/"), shell=True, cwd=here,
                             capture_output=True, text=True, timeout=600, env=dict(os.environ, PYTHONUNBUFFERED="1"))
        assert res.returncode == 0, f"`{line}` exited {res.returncode}:\n{res.stderr[-3000:]}"
        out.append(res)
    return out


@pytest.mark.long
def test_the_evaluation_quick_start_scores_the_node_and_the_local_map_as_the_readme_says(tmp_path):
    lines = quick_start("Evaluation")
    assert [line.split()[1:3] for line in lines] == [["simulate", "--sensor"], ["eval", "--online"], ["eval", "--map"]]
    _, online, mapped = run_as_written(lines, tmp_path)
    out = tmp_path / "occmae"
    drive = str(out / "drive_vlp16")
    # the node's single-cloud output: every method scored, per band, with the simulated scene's own truth
    data = json.loads((out / "online.json").read_text())
    assert data["sources"] == [drive] and data["checkpoint"].endswith("realtime_sim.pth") and data["frames"] == 7
    for method in ("model", "input", "dilation"):
        assert set(data[method]["bands"]) == {"0-30", "30-50", "50-inf"}
        assert 0.0 < data[method]["overall"]["iou"] < 1.0
    assert data["input"]["overall"]["precision"] == 1.0  # a frame's own returns are occupied in its truth
    assert data["model"]["overall"]["iou"] > data["input"]["overall"]["iou"]
    assert "true_scene" in data and "model    overall" in online.stdout.replace("model     overall", "model    overall")
    assert len(list((out / "online_png").glob("frame_*.png"))) == data["frames"]  # one picture per frame
    assert (out / "online_png" / "reliability.png").stat().st_size > 10_000
    # the local map, causal, beside OctoMap fusing the raw clouds, in the JSON layout docs/cli.md names
    data = json.loads((out / "map.json").read_text())
    assert data["frames"] == 7 and data["scored_frames"] == 2 and data["voxel_size"] == [0.4, 0.4, 0.2]
    assert data["sources"] == [drive] and data["checkpoint"].endswith("realtime_sim.pth")
    for m in ("map", "octomap", "single", "input"):
        assert set(data[m]) >= {"iou", "per_drive"} and list(data[m]["per_drive"]) == ["drive_vlp16"]
        assert 0.0 < data[m]["iou"] < 1.0
    assert data["input"]["precision"] == 1.0
    # two clouds fused when frames 0 and 1 are judged: the map publishes a completion only once four clouds agree,
    # so it is the most precise answer, and above the cloud itself (OctoMap's 0.4 m cubes, two of the map's voxels
    # high, score higher than the map this early: docs/limits.md)
    assert data["map"]["precision"] > max(data["octomap"]["precision"], data["single"]["precision"])
    assert data["map"]["iou"] > data["input"]["iou"]
    assert 0 < data["cost_ms"]["map_per_cloud"] < data["cost_ms"]["octomap_per_cloud"]
    assert "map " in mapped.stdout and "octomap " in mapped.stdout
    assert (out / "map_png" / "map_drive_vlp16.png").stat().st_size > 10_000


def test_the_export_quick_start_writes_openpcdets_backbone_keys(tmp_path):
    (res,) = run_as_written(quick_start("Export to OpenPCDet"), tmp_path)
    state = torch.load(tmp_path / "occmae" / "second_pretrained.pth", weights_only=True)["model_state"]
    assert state and all(k.startswith("backbone_3d.") for k in state)
    assert state["backbone_3d.conv_input.0.weight"].shape[-1] == 4  # x, y, z, intensity in
    assert "backbone_3d.conv_input.0.weight" in res.stdout
