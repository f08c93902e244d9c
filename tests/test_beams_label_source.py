"""BEAM_LABELS: one grammar, one default and one labelling for every key that sets it (the
middle domain's LIDAR_DISTILL.BEAM_LABELS, DATA_CONFIG_TAR.PSEUDO_BEAMS.BEAM_LABELS, the pcdet
adapter's LIDAR_DISTILL.BEAM_LABELS), and the pcdet adapter's removed EVAL_ON."""
from __future__ import annotations

from typing import Dict

import numpy as np
import pytest

from st3d_plugin.beams.downsample import frame_seed
from st3d_plugin.beams.label_source import (BEAM_LABELS_FORMS, DEFAULT_BEAM_LABELS,
                                            BeamLabelSource)
from st3d_plugin.beams.labelling import label_beams
from st3d_plugin.beams.plan import parse_mode
from st3d_plugin.beams.sensor_labeller import SensorLabeller
from st3d_plugin.data.paired import MiddleDomainDataset
from st3d_plugin.distill.progressive import resolve_ld_config
from st3d_plugin.errors import InputError
from st3d_plugin.integrations import pcdet_entry
from st3d_plugin.integrations.pcdet_adapter import PairedPcdetDataset
from st3d_plugin.selftrain.target_dataset import split_target_config
from test_beams_labelling import synthetic_scan

BEAMS = 16
STAGE = parse_mode("8", BEAMS)
RING_COLUMN = 4  # the scans below: x, y, z, intensity, ring


class Frames:
    """What the middle domain reads of a KittiDataset to label frames (the pcdet adapter reads
    nothing of its dataset until a sample is drawn)."""

    gt_sampler = None

    def __init__(self, scans: Dict[str, np.ndarray]) -> None:
        self.scans = scans
        self.frame_ids = sorted(scans)

    def __len__(self) -> int:
        return len(self.scans)

    def get_lidar(self, frame_id: str) -> np.ndarray:
        return self.scans[frame_id]


@pytest.fixture(scope="module")
def scans():
    out = {}
    for seed, frame_id in enumerate(("000000", "000001")):
        pts, ring = synthetic_scan(num_beams=BEAMS, points_per_beam=400, seed=seed)
        out[frame_id] = (np.c_[pts, ring].astype(np.float32), ring)
    return out


def entry_points(text: str, frames: Frames):
    """The source each of the three keys makes of ``text``, through its own config reader, and
    the dataset that labels with it (None: that key refuses ``text``)."""
    ld = resolve_ld_config({"SOURCE_PROFILE": "vlp16", "TARGET_MODE": "8", "BEAM_LABELS": text})
    middle = MiddleDomainDataset(frames, STAGE, beam_labels=ld.BEAM_LABELS, with_teacher=False)
    _, _, target_source = split_target_config({"PSEUDO_BEAMS": {
        "SOURCE_PROFILE": "vlp16", "MODE": "8", "BEAM_LABELS": text}})
    target = MiddleDomainDataset(frames, STAGE, beam_labels=target_source, with_teacher=False)
    pcdet = None
    if text != "ring":  # pcdet samples have no ring channel beside their columns
        block = {"SOURCE_PROFILE": "kitti_hdl64e", "STAGES": ["32"], "BEAM_LABELS": text}
        pcdet = PairedPcdetDataset(frames, STAGE, pcdet_entry.resolve_pcdet_ld(block).BEAM_LABELS)
    return middle, target, pcdet


@pytest.mark.parametrize("text", ["ring", "ring_or_default", "default", "kmeans", "uniform",
                                  f"ring:{RING_COLUMN}", f"row:{RING_COLUMN}"])
def test_the_same_string_parses_and_labels_identically_from_every_key(text, scans):
    frames = Frames({frame_id: points for frame_id, (points, _) in scans.items()})
    middle, target, pcdet = entry_points(text, frames)
    assert middle.beam_labels == target.beam_labels == BeamLabelSource.parse(text)
    frame_id = "000001"
    points, ring = scans[frame_id]
    for channel in (ring, None):  # a KITTI-layout frame with and without its ring sidecar
        if text == "ring" and channel is None:
            continue
        labels = middle._labels(points, channel, frame_id)
        np.testing.assert_array_equal(target._labels(points, channel, frame_id), labels)
        if channel is not None or text in ("kmeans", "uniform") or ":" in text:
            # read labels and per-frame methods: the sidecar's / the column's lasers
            assert np.mean(labels == (BEAMS - 1 - ring if text.startswith("row") else ring)) > 0.99
    if pcdet is None:
        return
    assert pcdet.beam_source == middle.beam_labels
    seed = frame_seed(frame_id, 0)
    labels = pcdet.beam_source.labels(points, BEAMS, seed=seed, source="f")
    if text in ("default", "ring_or_default"):
        # the adapter fits each frame (pcdet datasets share no way to read a reference frame);
        # the middle domain fits the split's first frame once
        np.testing.assert_array_equal(labels, label_beams(points, BEAMS, seed=seed))
    else:
        np.testing.assert_array_equal(labels, middle._labels(points, None, frame_id))


def test_the_default_is_ring_else_the_default_labeller(scans):
    points, ring = scans["000000"]
    source = BeamLabelSource.parse(DEFAULT_BEAM_LABELS)
    assert source == BeamLabelSource.parse("ring_or_default")
    assert MiddleDomainDataset(Frames({}), STAGE, with_teacher=False).beam_labels == source
    assert resolve_ld_config({"SOURCE_PROFILE": "vlp16", "TARGET_MODE": "8"}).BEAM_LABELS == \
        DEFAULT_BEAM_LABELS
    assert pcdet_entry.resolve_pcdet_ld({"SOURCE_PROFILE": "kitti_hdl64e", "STAGES": ["32"]}
                                        ).BEAM_LABELS == DEFAULT_BEAM_LABELS
    np.testing.assert_array_equal(source.labels(points, BEAMS, ring.astype(np.float32)), ring)
    np.testing.assert_array_equal(source.labels(points, BEAMS, seed=3),
                                  label_beams(points, BEAMS, "default", seed=3))
    labeller = source.labeller(BEAMS, reference=lambda: points, reference_name="frame 0")
    assert isinstance(labeller, SensorLabeller) and labeller.fits_once
    np.testing.assert_array_equal(source.labels(points, BEAMS, labeller=labeller),
                                  labeller.labels(points))
    assert BeamLabelSource.parse("ring").labeller(BEAMS) is None


def test_strict_ring_without_a_channel_names_the_fallback(scans):
    points, _ = scans["000000"]
    with pytest.raises(InputError, match=r"frame 7: BEAM_LABELS='ring' reads the data's ring "
                                         r"channel, which this frame has none of: "
                                         r"'ring_or_default' labels such frames"):
        BeamLabelSource.parse("ring").labels(points, BEAMS, None, source="frame 7")
    with pytest.raises(InputError, match=r"LIDAR_DISTILL\.BEAM_LABELS='ring' reads the data's "
                                         r"ring channel, and pcdet samples carry none.*'ring:K'"):
        pcdet_entry.resolve_pcdet_ld({"SOURCE_PROFILE": "kitti_hdl64e", "STAGES": ["32"],
                                      "BEAM_LABELS": "ring"})


def test_columns_are_checked(scans):
    points, _ = scans["000000"]
    with pytest.raises(InputError, match=r"f: BEAM_LABELS='ring:5' but the points have 5 columns"):
        BeamLabelSource.parse("ring:5").labels(points, BEAMS, source="f")
    with pytest.raises(InputError, match=r"should lie in \[0, num_beams=8\)"):
        BeamLabelSource.parse("ring:4").labels(points, 8)


@pytest.mark.parametrize("bad", ["rings", "ring:", "ring:x", "ring:-1", "column:3", "Default",
                                 "", None, 3, ["ring"]])
def test_bad_forms_give_one_message_naming_the_key_and_the_forms(bad):
    reads = [("BEAM_LABELS", lambda: BeamLabelSource.parse(bad)),
             ("BEAM_LABELS", lambda: MiddleDomainDataset(Frames({}), STAGE, beam_labels=bad)),
             ("LIDAR_DISTILL.BEAM_LABELS", lambda: resolve_ld_config(
                 {"SOURCE_PROFILE": "vlp16", "TARGET_MODE": "8", "BEAM_LABELS": bad})),
             ("DATA_CONFIG_TAR.PSEUDO_BEAMS.BEAM_LABELS", lambda: split_target_config(
                 {"PSEUDO_BEAMS": {"SOURCE_PROFILE": "vlp16", "MODE": "8", "BEAM_LABELS": bad}})),
             ("LIDAR_DISTILL.BEAM_LABELS", lambda: pcdet_entry.resolve_pcdet_ld(
                 {"SOURCE_PROFILE": "kitti_hdl64e", "STAGES": ["32"], "BEAM_LABELS": bad}))]
    assert "'ring'" in BEAM_LABELS_FORMS and "'ring_or_default'" in BEAM_LABELS_FORMS
    for key, read in reads:
        with pytest.raises(InputError) as err:
            read()
        assert str(err.value) == f"{key}={bad!r} should be {BEAM_LABELS_FORMS}"


def test_eval_on_is_refused_naming_what_replaced_it():
    block = {"SOURCE_PROFILE": "kitti_hdl64e", "STAGES": ["32"], "EVAL_ON": "source_thinned"}
    with pytest.raises(InputError, match=r"LIDAR_DISTILL\.EVAL_ON was removed: .* the "
                                         r"DATA_CONFIG_TAR of the --cfg_file given to ST3D's "
                                         r"test\.py.*kitti-configs"):
        pcdet_entry.resolve_pcdet_ld(block)
    assert "EVAL_ON" not in pcdet_entry.PCDET_LD_KEYS
    for path in sorted(pcdet_entry.PCDET_CONFIGS.rglob("*.yaml")):
        assert "EVAL_ON" not in path.read_text(), path
