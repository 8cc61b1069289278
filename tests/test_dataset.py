import numpy as np
import pytest

from gs_core.dataset import Dataset, DatasetError, DatasetWriter, import_tum, read_trajectory, write_depth, \
    write_rgb
from tests.helpers import small_rig, synthetic_frames


def write_sequence(root, count=4):
    rig = small_rig()
    frames = synthetic_frames(rig, count)
    with DatasetWriter(root, rig) as writer:
        for frame in frames:
            writer.write(frame)
    return rig, frames


def test_round_trip_images_motor_and_ground_truth(tmp_path):
    rig, frames = write_sequence(tmp_path / "seq")
    dataset = Dataset(tmp_path / "seq")
    assert len(dataset) == 4
    assert dataset.rig.camera_names == rig.camera_names
    for original, read in zip(frames, dataset):
        assert read.timestamp == pytest.approx(original.timestamp, abs=1e-6)
        assert read.motor_angle == pytest.approx(original.motor_angle)
        np.testing.assert_allclose(read.T_world_rig_gt, original.T_world_rig_gt, atol=1e-8)
        for name in rig.camera_names:
            assert np.array_equal(read.images[name].rgb, original.images[name].rgb)
            # millimetre PNG: half a millimetre of rounding at most
            assert np.abs(read.images[name].depth - original.images[name].depth).max() <= 0.0005 + 1e-6
            assert read.images[name].depth[0, 0] == 0.0


def test_per_camera_ground_truth_is_camera_to_world(tmp_path):
    rig, frames = write_sequence(tmp_path / "seq")
    stamps, poses = read_trajectory(tmp_path / "seq" / "up" / "groundtruth.txt")
    assert len(stamps) == len(frames)
    np.testing.assert_allclose(poses[2], frames[2].T_world_rig_gt @ rig.camera("up").T_base_cam, atol=1e-8)


def test_missing_image_is_named(tmp_path):
    write_sequence(tmp_path / "seq")
    victim = sorted((tmp_path / "seq" / "mid" / "depth").iterdir())[1]
    victim.unlink()
    with pytest.raises(DatasetError, match=str(victim)):
        Dataset(tmp_path / "seq")


def test_mismatched_counts_are_reported(tmp_path):
    write_sequence(tmp_path / "seq")
    listing = tmp_path / "seq" / "down" / "depth.txt"
    listing.write_text("\n".join(listing.read_text().splitlines()[:-1]) + "\n")
    with pytest.raises(DatasetError, match="down"):
        Dataset(tmp_path / "seq")


def test_unreadable_image_is_named(tmp_path):
    write_sequence(tmp_path / "seq")
    victim = sorted((tmp_path / "seq" / "up" / "rgb").iterdir())[0]
    victim.write_bytes(b"not a png")
    with pytest.raises(DatasetError, match=str(victim)):
        Dataset(tmp_path / "seq").frame(0)


@pytest.mark.parametrize("pose, words", [("nan 0 0 0 0 0 1", "not finite"),
                                         ("0 0 0 0 0 0 0", "norm 0, not a rotation"),
                                         ("0 0 0 0 0 0 2", "norm 2, not a rotation")])
def test_a_ground_truth_pose_that_is_no_pose_is_refused(tmp_path, pose, words):
    write_sequence(tmp_path / "seq")
    truth = tmp_path / "seq" / "groundtruth.txt"
    lines = truth.read_text().splitlines()
    first = next(i for i, line in enumerate(lines) if not line.startswith("#"))
    lines[first] = lines[first].split()[0] + " " + pose
    truth.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=f"pose 0 .*{words}"):
        Dataset(tmp_path / "seq")


def test_missing_rig_yaml(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="rig.yaml"):
        Dataset(tmp_path / "empty")


def test_import_plain_tum_sequence(tmp_path):
    tum = tmp_path / "tum"
    (tum / "rgb").mkdir(parents=True)
    (tum / "depth").mkdir()
    rng = np.random.default_rng(0)
    rgb_lines, depth_lines, gt_lines = [], [], []
    for i in range(3):
        t_rgb, t_depth = 100.0 + i * 0.1, 100.0 + i * 0.1 + 0.004    # TUM streams are not in sync
        write_rgb(tum / "rgb" / f"{t_rgb:.6f}.png", rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
        write_depth(tum / "depth" / f"{t_depth:.6f}.png", np.full((48, 64), 1.5, np.float32), 5000.0)
        rgb_lines.append(f"{t_rgb:.6f} rgb/{t_rgb:.6f}.png")
        depth_lines.append(f"{t_depth:.6f} depth/{t_depth:.6f}.png")
        gt_lines.append(f"{t_rgb + 0.001:.6f} {i * 0.1} 0 0 0 0 0 1")
    (tum / "rgb.txt").write_text("# colour\n" + "\n".join(rgb_lines) + "\n")
    (tum / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (tum / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    dataset = import_tum(tum, tmp_path / "rig_seq")
    assert len(dataset) == 3
    assert dataset.rig.camera_names == ("mid",)
    frame = dataset.frame(2)
    assert frame.images["mid"].depth[10, 10] == pytest.approx(1.5, abs=1e-3)
    assert frame.T_world_rig_gt[0, 3] == pytest.approx(0.2)


def test_a_dataset_whose_rig_has_lens_distortion_is_refused(tmp_path):
    write_sequence(tmp_path / "seq")
    rig_yaml = tmp_path / "seq" / "rig.yaml"
    text = rig_yaml.read_text()
    assert "D: [0.0, 0.0, 0.0, 0.0, 0.0]" in text
    rig_yaml.write_text(text.replace("D: [0.0, 0.0, 0.0, 0.0, 0.0]", "D: [-0.05, 0.01, 0.0, 0.0, 0.0]", 1))
    with pytest.raises(DatasetError, match="lens distortion D"):
        Dataset(tmp_path / "seq")
