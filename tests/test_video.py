"""A real camera's front end and `ommatidia video`: frame sources, the detectors, the
appearance features, the ground-truth readers, clear errors, and PETS 2009 end to end."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from camera_agent.video import (FrameSource, HsvHistogram, OnnxDetector,
                                OnnxReid, VideoError)
from services.export import TrackFileError, write_mot_boxes
from services.ground_truth import read_cvml_boxes, read_ground_truth
from services.metrics import iou_matrix
from shared_data import data_root
from test_mesh import router  # noqa: F401  (the fixture: a Zenoh router on loopback)

DATA = data_root() or Path(__file__).resolve().parents[1].parent / "shared" / "data"
PETS = DATA / "pets2009-s2l1"
VIDEO, PETS_GT, PETS_CAMERA = PETS / "vtest.avi", PETS / "PETS2009-S2L1.xml", PETS / "View_001.xml"
MODEL = DATA / "models" / "ssdlite_mobilenet_v2_coco.onnx"


def needs(*paths: Path):
    """The shared_data mark (conftest.py) for these paths under DATA."""
    return pytest.mark.shared_data(*(str(p.relative_to(DATA)) for p in paths))


@pytest.fixture(autouse=True)
def one_thread():
    """The test machine's 2 cores are shared: OpenCV's resizing and colour conversions
    on one thread, so that they do not contend with onnxruntime's."""
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    yield
    cv2.setNumThreads(threads)


CVML = """<?xml version="1.0" encoding="utf-8"?>
<dataset>
   <frame number="0">
      <objectlist>
         <object id="9"><box h="80" w="30" xc="100" yc="200"/></object>
         <object id="15"><box h="40.5" w="20" xc="10.5" yc="20.25"/></object>
      </objectlist>
      <grouplist>
         <group id="1"><box h="100" w="100" xc="60" yc="100"/></group>
      </grouplist>
   </frame>
   <frame number="2">
      <objectlist/>
   </frame>
   <frame number="1">
      <objectlist>
         <object id="9"><box h="80" w="30" xc="102" yc="201"/></object>
      </objectlist>
   </frame>
</dataset>
"""


def test_cvml_boxes_are_corners_of_persons_by_frame(tmp_path):
    path = tmp_path / "gt.xml"
    path.write_text(CVML)
    frames = read_cvml_boxes(path)
    assert list(frames) == [0, 1, 2]  # sorted, empty frames kept
    ids, boxes = frames[0]
    assert ids.tolist() == [9, 15]  # the group's box is not a person
    np.testing.assert_allclose(boxes, [[85, 160, 115, 240], [0.5, 0.0, 20.5, 40.5]])
    assert frames[2][0].size == 0 and frames[2][1].shape == (0, 4)
    assert read_ground_truth(path).targets[1][0].tolist() == [9]


def test_motchallenge_ground_truth_reads_by_suffix(tmp_path):
    path = tmp_path / "gt.txt"
    write_mot_boxes(path, [(0, 3, 10.0, 20.0, 40.0, 100.0), (5, 3, 12.0, 20.0, 42.0, 100.0)])
    frames = read_ground_truth(path).targets
    assert list(frames) == [0, 5]
    np.testing.assert_allclose(frames[5][1], [[12, 20, 42, 100]], atol=1e-3)


MOT17_GT = """\
1,1,10,20,30,80,1,1,1.0
1,2,100,20,30,80,0,1,0.2
1,3,200,20,30,80,1,7,1.0
1,4,300,20,60,40,1,3,1.0
2,1,12,20,30,80,1,1,0.9
"""


def test_motchallenge_flags_and_classes_decide_what_is_scored(tmp_path):
    # MOT16/17 columns 7 and 8: a row marked 0 is ignored, only pedestrians (class 1)
    # are targets; a static person (7) is a distractor; a car (3) is nobody
    path = tmp_path / "gt.txt"
    path.write_text(MOT17_GT)
    truth = read_ground_truth(path)
    assert {f: ids.tolist() for f, (ids, _) in truth.targets.items()} == {0: [1], 1: [1]}
    assert truth.distractors[0][0].tolist() == [3]
    # a track on the target scores, one on the static person is left out (neither a
    # match nor a false positive), one on the car is a false positive
    boxes = np.array([[9, 19, 39, 99], [199, 19, 229, 99], [299, 19, 359, 59.0]])
    gt_ids, gt_boxes, ids, kept = truth.scored(0, np.array([7, 8, 9]), boxes)
    assert gt_ids.tolist() == [1] and ids.tolist() == [7, 9]
    np.testing.assert_allclose(kept, boxes[[0, 2]])
    # plain rows (MOT15, our exports) are all pedestrians to score
    plain = tmp_path / "plain.txt"
    plain.write_text("1,5,10,20,30,80\n1,6,50,20,30,80,-1,-1,-1,-1\n")
    assert read_ground_truth(plain).targets[0][0].tolist() == [5, 6]
    bad = tmp_path / "bad.txt"
    bad.write_text("1,5,10,20,30,80,1,walker,1\n")
    with pytest.raises(TrackFileError, match=r"bad.txt:1: class 'walker' is not a number"):
        read_ground_truth(bad)


@pytest.mark.parametrize("text, says", [
    ("<dataset><frame number='0'><objectlist>", "not well-formed XML"),
    ("<annotation/>", "<dataset> root"),
    ("<dataset><frame number='0'><objectlist><object id='1'><box xc='1' yc='2' w='x' h='4'/>"
     "</object></objectlist></frame></dataset>", "w='x'"),
    ("<dataset><frame number='zero'/></dataset>", "number='zero'"),
])
def test_bad_cvml_files_are_named(tmp_path, text, says):
    path = tmp_path / "bad.xml"
    path.write_text(text)
    with pytest.raises(TrackFileError, match="bad.xml") as err:
        read_cvml_boxes(path)
    assert says in str(err.value)


def test_missing_ground_truth_is_named(tmp_path):
    with pytest.raises(TrackFileError, match="nothing.xml: no such ground-truth file"):
        read_ground_truth(tmp_path / "nothing.xml")


@needs(PETS_GT)
def test_pets_ground_truth_counts():
    frames = read_ground_truth(PETS_GT).targets
    assert len(frames) == 795 and min(frames) == 0 and max(frames) == 794
    assert len({int(i) for ids, _ in frames.values() for i in ids}) == 19
    assert sum(len(ids) for ids, _ in frames.values()) == 4650
    boxes = np.concatenate([b for _, b in frames.values()])
    assert (boxes[:, 2] > boxes[:, 0]).all() and (boxes[:, 3] > boxes[:, 1]).all()


# -- frame sources ----------------------------------------------------------------------
def _images(folder: Path, n: int) -> list[np.ndarray]:
    folder.mkdir()
    images = [np.full((48, 64, 3), 20 * k, dtype=np.uint8) for k in range(n)]
    for k, image in enumerate(images):
        cv2.imwrite(str(folder / f"frame_{k:03d}.png"), image)
    (folder / "notes.txt").write_text("not a frame")
    return images


def test_image_folder_source_in_name_order(tmp_path):
    images = _images(tmp_path / "frames", 4)
    source = FrameSource(tmp_path / "frames", fps=5.0)
    assert (source.width, source.height, source.frame_count) == (64, 48, 4)
    frames = list(source.frames())
    assert [f.index for f in frames] == [0, 1, 2, 3]
    assert [f.time for f in frames] == [0.0, 0.2, 0.4, 0.6]
    for frame, image in zip(frames, images):
        np.testing.assert_array_equal(frame.image, image)
    assert len(list(FrameSource(tmp_path / "frames").frames(limit=2))) == 2


@needs(VIDEO)
def test_video_file_source():
    source = FrameSource(VIDEO)
    assert (source.width, source.height, source.fps, source.frame_count) == (768, 576, 10.0, 795)
    frames = list(source.frames(limit=3))
    assert [f.index for f in frames] == [0, 1, 2]
    assert frames[1].time == pytest.approx(0.1)
    assert frames[0].image.shape == (576, 768, 3) and frames[0].image.dtype == np.uint8


def test_missing_and_unreadable_sources_are_named(tmp_path):
    with pytest.raises(VideoError, match="nowhere.avi: no such file"):
        FrameSource(tmp_path / "nowhere.avi")
    (tmp_path / "broken.avi").write_bytes(b"not a video at all")
    with pytest.raises(VideoError, match="broken.avi: not a video OpenCV can read"):
        FrameSource(tmp_path / "broken.avi")
    (tmp_path / "empty").mkdir()
    with pytest.raises(VideoError, match="empty: a folder with no images"):
        FrameSource(tmp_path / "empty")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "0.png").write_bytes(b"no png")
    with pytest.raises(VideoError, match="0.png: not an image"):
        FrameSource(tmp_path / "bad")


# -- detectors and features -------------------------------------------------------------
@pytest.fixture(scope="module")
def pets_frames():
    truth = read_ground_truth(PETS_GT).targets
    frames = [f for f in FrameSource(VIDEO).frames(limit=201) if f.index % 50 == 0]
    return [(f.image, truth[f.index][1]) for f in frames]


def _found(boxes: np.ndarray, truth: np.ndarray, iou: float = 0.5) -> float:
    """Fraction of the true boxes that some detection overlaps by ``iou``."""
    return float((iou_matrix(truth, boxes).max(axis=1, initial=0) >= iou).mean())


@needs(MODEL, VIDEO, PETS_GT)
def test_onnx_detector_finds_the_people_of_pets(pets_frames):
    detector = OnnxDetector(MODEL, score_threshold=0.2)
    found, somebody = [], []
    for image, truth in pets_frames:
        boxes, scores = detector.detect(image)
        assert boxes.shape == (len(scores), 4) and (scores >= 0.2).all()
        found.extend(iou_matrix(truth, boxes).max(axis=1, initial=0) >= 0.3)
        somebody.extend(iou_matrix(boxes, truth).max(axis=1) >= 0.3)
    assert np.mean(found) >= 0.6 and np.mean(somebody) >= 0.9


@needs(MODEL, VIDEO, PETS_GT)
def test_tiles_find_more_than_the_whole_frame(pets_frames):
    tiled, whole = OnnxDetector(MODEL, tiles=(2, 1)), OnnxDetector(MODEL, tiles=(1, 1))
    found = [(_found(tiled.detect(i)[0], t), _found(whole.detect(i)[0], t)) for i, t in pets_frames]
    assert np.mean([a for a, _ in found]) > np.mean([b for _, b in found])


def test_hog_is_not_offered_and_says_what_to_give_instead():
    from services.video import open_detector
    with pytest.raises(VideoError, match="--detector hog: OpenCV's HOG people detector is "
                                         "not offered .* give an SSD ONNX model"):
        open_detector("hog", None, (2, 1))
    with pytest.raises(VideoError, match="no --detector: give an SSD ONNX person detector"):
        open_detector(None, None, (2, 1))


def test_missing_and_wrong_models_are_named(tmp_path):
    with pytest.raises(VideoError, match="none.onnx: no such detector model"):
        OnnxDetector(tmp_path / "none.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"\x00junk")
    with pytest.raises(VideoError, match="junk.onnx: not an ONNX model"):
        OnnxDetector(tmp_path / "junk.onnx")
    with pytest.raises(VideoError, match="none.onnx: no such re-identification model"):
        OnnxReid(tmp_path / "none.onnx")


@needs(MODEL)
def test_a_detector_is_not_a_reid_model():
    with pytest.raises(VideoError, match="fixed image input"):
        OnnxReid(MODEL)


def test_hsv_histograms_are_unit_vectors_that_tell_colours_apart():
    image = np.zeros((100, 200, 3), dtype=np.uint8)
    image[:, :100] = (0, 0, 200)    # a red person on the left,
    image[:, 100:] = (200, 0, 0)    # a blue one on the right
    image[50:, 100:] = (0, 200, 0)  # who wears green trousers
    extractor = HsvHistogram()
    boxes = np.array([[10, 0, 90, 100], [20, 5, 80, 95], [110, 0, 190, 100], [-5, 90, 3, 140]])
    feats = extractor.features(image, boxes)
    assert feats.shape == (4, extractor.dim) and feats.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(feats, axis=1), 1.0, rtol=1e-5)
    assert feats[0] @ feats[1] == pytest.approx(1.0)  # one colour, any crop of it
    assert feats[0] @ feats[2] < 0.1                  # other colours
    top, bottom = np.split(feats[2], 2)
    assert top @ bottom < 0.1  # shirt and trousers are described apart
    assert extractor.features(image, np.zeros((0, 4))).shape == (0, extractor.dim)


# -- `ommatidia video` ------------------------------------------------------------------
def _video_cli(*args: str) -> int:
    from services.cli import main
    return main(["video", *map(str, args)])


@needs(VIDEO, PETS_GT, PETS_CAMERA, MODEL)
def test_video_cli_tracks_the_start_of_pets(tmp_path, capsys):
    """The first 100 frames of PETS 2009 S2.L1 end to end; the whole sequence scores
    MOTA 73, IDF1 70 at IoU 0.5 (the README), the bars here leave room for a slower
    or different machine's onnxruntime."""
    import json
    out, metrics = tmp_path / "tracks.mp4", tmp_path / "run" / "metrics.json"
    metrics.parent.mkdir()  # an output folder is never made silently
    assert _video_cli(VIDEO, "--calibration", PETS_CAMERA, "--detector", MODEL, "--gt",
                      PETS_GT, "--frames", 100, "--json", metrics, "--output", out,
                      "--quiet") == 0
    printed = capsys.readouterr().out
    assert "IoU 0.5" in printed and "IoU 0.3" in printed and "frames per second" in printed
    summary = json.loads(metrics.read_text())
    assert summary["frames"] == 100 and summary["fps"] > 0
    strict, loose = summary["image_plane"]["iou_0.5"], summary["image_plane"]["iou_0.3"]
    assert strict["mota"] >= 55 and strict["idf1"] >= 55
    assert loose["mota"] >= strict["mota"] and strict["num_frames"] == 100
    video = cv2.VideoCapture(str(out))
    assert video.get(cv2.CAP_PROP_FRAME_COUNT) == 100
    assert (video.get(cv2.CAP_PROP_FRAME_WIDTH), video.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (768, 576)


@needs(VIDEO, PETS_CAMERA, MODEL)
def test_video_cli_shows_the_camera_live(tmp_path):
    """`video --view FILE.rrd`: the camera's pictures, detections and tracks, read back
    with Rerun's reader."""
    rerun = pytest.importorskip("rerun.chunk")
    path = tmp_path / "video.rrd"
    assert _video_cli(VIDEO, "--calibration", PETS_CAMERA, "--detector", MODEL, "--frames",
                      8, "--view", path, "--quiet") == 0
    chunks = rerun.RrdReader(path).stream().to_chunks()
    image = f"/world/cameras/{VIDEO.stem}/image"
    assert {image, f"{image}/frame", f"{image}/detections", f"{image}/tracks",
            "/world/tracks"} <= {c.entity_path for c in chunks}
    frames = [c for c in chunks if c.entity_path == f"{image}/frame"]
    assert sum(c.num_rows for c in frames) == 8


@pytest.fixture
def frames_768(tmp_path):
    """Two blank frames of PETS's size, as an image folder."""
    folder = tmp_path / "frames"
    folder.mkdir()
    for k in range(2):
        cv2.imwrite(str(folder / f"{k}.png"), np.zeros((576, 768, 3), dtype=np.uint8))
    return folder


def _fails_naming(capsys, name: str, *args) -> str:
    assert _video_cli(*args) == 2
    err = capsys.readouterr().err
    assert err.startswith("ommatidia: ") and name in err and "Traceback" not in err
    return err


@needs(PETS_CAMERA, MODEL)
def test_video_cli_errors_name_the_file_before_any_frame(tmp_path, capsys, frames_768):
    out = tmp_path / "out.mp4"
    _fails_naming(capsys, "missing.avi: no such file", tmp_path / "missing.avi",
                  "--calibration", PETS_CAMERA, "--output", out)
    (tmp_path / "junk.avi").write_bytes(b"junk")
    _fails_naming(capsys, "junk.avi: not a video", tmp_path / "junk.avi",
                  "--calibration", PETS_CAMERA)
    _fails_naming(capsys, "none.onnx: no such detector model", frames_768,
                  "--calibration", PETS_CAMERA, "--detector", tmp_path / "none.onnx",
                  "--output", out)
    _fails_naming(capsys, "gt.xml: no such ground-truth file", frames_768, "--calibration",
                  PETS_CAMERA, "--detector", MODEL, "--gt", tmp_path / "gt.xml")
    assert not out.exists()  # nothing was processed
    _fails_naming(capsys, f"{tmp_path}: OpenCV cannot write an MP4 video", frames_768,
                  "--calibration", PETS_CAMERA, "--detector", MODEL, "--output", tmp_path)
    (tmp_path / "small").mkdir()
    cv2.imwrite(str(tmp_path / "small" / "0.png"), np.zeros((48, 64, 3), dtype=np.uint8))
    _fails_naming(capsys, "calibrated for 768x576 images, but the video's are 64x48",
                  tmp_path / "small", "--calibration", PETS_CAMERA)


def test_video_cli_bad_calibration_is_named(tmp_path, capsys, frames_768):
    _fails_naming(capsys, "nothing.xml: calibration file not found", frames_768,
                  "--calibration", tmp_path / "nothing.xml")
    (tmp_path / "cam.xml").write_text("<Camera><Geometry width='768'/></Camera>")
    _fails_naming(capsys, "cam.xml", frames_768, "--calibration", tmp_path / "cam.xml")


class _StubReidSession:
    """An onnxruntime session's surface: a re-id 'network' whose feature is the mean of
    each input channel, so that what the crops went in as can be read back."""

    def __init__(self, input_shape):
        self.input_shape = input_shape
        self.batches = []

    def get_inputs(self):
        return [type("Input", (), {"name": "images", "shape": self.input_shape})]

    def get_outputs(self):
        return [type("Output", (), {"name": "features", "shape": ["n", 3]})]

    def run(self, names, feeds):
        batch = feeds["images"]
        self.batches.append(batch.shape)
        axes = (2, 3) if batch.shape[1] == 3 else (1, 2)
        return [batch.mean(axis=axes)]


@pytest.mark.parametrize("shape, layout", [(["n", 3, 64, 32], (2, 3, 64, 32)),
                                           ([1, 64, 32, 3], (1, 64, 32, 3))])
def test_reid_crops_in_the_models_layout_and_size(monkeypatch, shape, layout):
    import camera_agent.video as video
    session = _StubReidSession(shape)
    monkeypatch.setattr(video, "_onnx_session", lambda path, what: session)
    reid = OnnxReid("stub.onnx")
    assert (reid.size, reid.dim) == ((32, 64), 3)
    image = np.zeros((100, 100, 3), dtype=np.uint8)
    image[:, :50] = (0, 0, 255)  # red (BGR) on the left, blue on the right
    image[:, 50:] = (255, 0, 0)
    feats = reid.features(image, np.array([[0, 0, 40, 100], [60, 0, 100, 100]]))
    assert session.batches[0] == layout  # a fixed batch of 1 runs crop by crop
    np.testing.assert_allclose(np.linalg.norm(feats, axis=1), 1.0, rtol=1e-5)
    # RGB in, ImageNet-normalised: the red crop's first channel is its largest
    assert feats[0].argmax() == 0 and feats[1].argmax() == 2


def test_reid_model_with_a_fixed_batch_above_one_is_refused(monkeypatch):
    import camera_agent.video as video
    monkeypatch.setattr(video, "_onnx_session", lambda path, what: _StubReidSession([8, 3, 64, 32]))
    with pytest.raises(VideoError, match="stub.onnx: a re-identification model needs"):
        OnnxReid("stub.onnx")


@needs(VIDEO, PETS_CAMERA, MODEL)
def test_a_mesh_camera_tracks_its_own_video(router):
    """`ommatidia camera --video`: a camera agent on a real Zenoh router that reads PETS
    frames, detects and tracks them in real time, publishes its estimates on its key,
    and ends with its video."""
    from protocol import decode_estimates, keys
    from services.mesh import MeshSettings, open_session
    from test_mesh import ommatidia

    received = []
    session = open_session(MeshSettings(connect=(router,)))
    try:
        session.declare_subscriber(keys.estimates("street-sparse", "cam1"),
                                   lambda s: received.append(
                                       decode_estimates(s.payload.to_bytes())))
        cam1 = ommatidia("camera", "street-sparse", "--id", "cam1", "--video", VIDEO,
                         "--calibration", PETS_CAMERA, "--detector", MODEL, "--frames", "12",
                         "--connect", router)
        _, err = cam1.communicate(timeout=120)
    finally:
        session.close()
    assert cam1.returncode == 0, err
    assert [m.frame for m in received] == list(range(12))
    assert len(received[-1].ids) >= 3  # PETS's first frames have 5 to 7 people in view


def test_a_video_camera_needs_its_calibration(capsys):
    from services.cli import main
    assert main(["camera", "street-sparse", "--id", "cam1", "--video", "x.avi"]) == 2
    assert "--video needs --calibration" in capsys.readouterr().err


@needs(VIDEO, PETS_CAMERA, MODEL)
def test_two_video_cameras_on_one_mesh_fuse_their_time_shifted_streams(router, tmp_path):
    """PETS's video split into two streams of alternate frames (3.5 fps each, the
    second one frame period, 1/7 s, after the first), each played as a live camera by
    its own agent on one mesh from a common start time: each fuses the other's
    messages at its own capture times (docs/time.md), and both end up reporting
    people under shared consensus ids."""
    import time

    from protocol import decode_estimates, keys
    from services.mesh import MeshSettings, open_session
    from test_mesh import ommatidia

    capture = cv2.VideoCapture(str(VIDEO))
    folders = {"cam1": tmp_path / "even", "cam2": tmp_path / "odd"}
    for folder in folders.values():
        folder.mkdir()
    for k in range(24):
        ok, image = capture.read()
        assert ok
        cv2.imwrite(str(folders["cam1" if k % 2 == 0 else "cam2"] / f"{k:04d}.png"), image)
    capture.release()
    received = {"cam1": [], "cam2": []}
    session = open_session(MeshSettings(connect=(router,)))
    start = time.time() + 8.0  # both agents are up by then
    try:
        for cam in received:
            session.declare_subscriber(keys.estimates("street-sparse", cam),
                                       lambda s, cam=cam: received[cam].append(
                                           decode_estimates(s.payload.to_bytes())))
        agents = [ommatidia("camera", "street-sparse", "--id", cam, "--video", str(folders[cam]),
                            "--fps", "3.5", "--start-at", f"{start + (cam == 'cam2') / 7.0:.6f}",
                            "--calibration", PETS_CAMERA, "--detector", MODEL,
                            "--connect", router) for cam in received]
        outputs = [a.communicate(timeout=180) for a in agents]
    finally:
        session.close()
    for agent, (_, err) in zip(agents, outputs):
        assert agent.returncode == 0, err
        assert "Traceback" not in err and "dropped" not in err, err
    shared = ({int(g) for m in received["cam1"] for g in m.global_ids}
              & {int(g) for m in received["cam2"] for g in m.global_ids})
    assert received["cam1"] and received["cam2"]
    assert len(shared) >= 2, (outputs[0][1][-1500:], outputs[1][1][-1500:])
