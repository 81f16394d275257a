"""vision/adapt.py, vision/adapt_load.py and `dlo-cell adapt`: the job's appearance learned in the cell."""
from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest

from drivers.sim.render import RenderStyle, SceneRenderer
from planning.validate import ConfigError
from vision import adapt as ad
from vision import shape_dataset as sd
from vision.pipeline import Perception

UNSEEN = (60, 125, 45)      # a green none of the four profiles has


@pytest.fixture(scope="module")
def scene():
    """One salmon job rendered as a green strip in dim light: LOAD frames at a stage-I node, and
    test frames of other nodes, with the truth masks."""
    job = next(j for j in sd.default_jobs() if j.dlo.name == "salmon")
    rng = np.random.default_rng(3)
    load_node = sd.sample_nodes([job], 1, rng, stage_mix=(1.0, 0.0, 0.0))[0][1]
    nodes = [nd for _, nd in sd.sample_nodes([job], 4, rng, stage_mix=(0.0, 0.5, 0.5))]
    cam = sd.dataset_camera([(job, nd) for nd in nodes + [load_node]])
    seen = dataclasses.replace(job.dlo, color_bgr=UNSEEN)
    style = RenderStyle().with_(texture=0.3, gain=(0.6, 0.7), clutter=(3, 3), clutter_food_like=0.0)
    r = SceneRenderer(cam, seen, tray=(job.surface.height, (-1.0, 1.0)), style=style, rng=np.random.default_rng(3))
    load = [r.render(load_node.shape, load_node.gripper, np.random.default_rng(100 + i))[0] for i in range(2)]
    test = [r.render(nd.shape, nd.gripper, np.random.default_rng(i)) for i, nd in enumerate(nodes)]
    model = ad.learn(load, [load_node.shape] * 2, cam, job.dlo, grippers=[load_node.gripper] * 2, source="test")
    return dict(job=job, cam=cam, load_node=load_node, load=load, nodes=nodes, test=test, model=model, renderer=r)


def test_em_recovers_a_known_mixture():
    rng = np.random.default_rng(0)
    mu = np.array([[40.0, 120.0, 140.0], [160.0, 130.0, 110.0]])
    x = np.vstack([rng.normal(mu[0], [3, 2, 2], (3000, 3)), rng.normal(mu[1], [5, 3, 1], (1000, 3))])
    m = ad.fit_mixture(x, 2, reg=0.01)
    order = np.argsort(m.means[:, 0])
    np.testing.assert_allclose(m.means[order], mu, atol=0.6)
    np.testing.assert_allclose(m.weights[order], [0.75, 0.25], atol=0.02)
    np.testing.assert_allclose(np.sqrt(np.diagonal(m.covs[order[1]])), [5, 3, 1], rtol=0.1)
    # log_pdf is the density it describes: the samples' mean log-likelihood is minus the mixture's
    # entropy (well separated components: H(weights) + the Gaussians' entropies, weighted)
    h_gauss = [0.5 * (3 * np.log(2 * np.pi * np.e) + np.log(np.prod(np.square(s)))) for s in ([3, 2, 2], [5, 3, 1])]
    h = -(0.75 * np.log(0.75) + 0.25 * np.log(0.25)) + 0.75 * h_gauss[0] + 0.25 * h_gauss[1]
    assert abs(m.log_pdf(x).mean() + h) < 0.05


def test_learned_model_separates_the_unseen_strip(scene):
    m = scene["model"]
    assert m.ok, m.note
    assert m.fit_iou > 0.8 and m.bg_false < 0.01
    assert m.n_frames == 2 and m.dlo == "salmon"
    # on frames it never saw (other shapes, other noise): the strip's pixels, not the scene's
    for img, truth in scene["test"]:
        s = ad.smoothed(m, img) > 0
        inner = cv2.erode(truth.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        assert s[inner].mean() > 0.8
        far = ~cv2.dilate(truth.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
        assert s[far].mean() < 0.01


def test_the_learned_model_does_not_depend_on_opencvs_rng_before_it(scene):
    """GrabCut starts its colour models from k-means on OpenCV's process-wide RNG: the same frames
    give the same model whatever drew from that RNG earlier in the process (an earlier dry run's
    LOAD did, and the next run's learned appearance, and with it which frames were usable, changed)."""
    def again():
        return ad.learn(scene["load"], [scene["load_node"].shape] * 2, scene["cam"], scene["job"].dlo,
                        grippers=[scene["load_node"].gripper] * 2, source="test").to_dict()
    first = again()
    cv2.randu(np.zeros((1000, 1)), 0.0, 1.0)            # another user of the RNG in between
    assert again() == first == scene["model"].to_dict()


def test_a_strip_the_colour_of_its_scene_gives_no_model(scene):
    """Fault: the strip is the background's colour; GrabCut cannot tell them: not used, and why."""
    job, cam, nd = scene["job"], scene["cam"], scene["load_node"]
    grey = dataclasses.replace(job.dlo, color_bgr=(100, 100, 100))
    style = RenderStyle.clean().with_(background_bgr=(100, 100, 100), noise_sigma=(3.0, 3.0))
    r = SceneRenderer(cam, grey, style=style, rng=np.random.default_rng(0))
    imgs = [r.render(nd.shape, nd.gripper, np.random.default_rng(i))[0] for i in range(2)]
    try:
        m = ad.learn(imgs, [nd.shape] * 2, cam, job.dlo, grippers=[nd.gripper] * 2)
    except ValueError as e:
        assert "no frame" in str(e)
        return
    assert not m.ok and ("IoU" in m.note or "scene" in m.note)
    p = Perception(None, cam, None, appearance=m)
    assert p.appearance_for(job) is None


def test_round_trip_and_bad_files(scene, tmp_path):
    m = scene["model"]
    path = m.save(tmp_path / "a.json")
    back = ad.AppearanceModel.load(path)
    np.testing.assert_array_equal(back.lut, m.lut)      # the record is the model: replay gets the same table
    assert back.ok and back.dlo == m.dlo
    d = m.to_dict()
    bad = json.loads(json.dumps(d))
    bad["strip"]["covs"][0] = [[1, 0, 0], [0, -1, 0], [0, 0, 1]]
    with pytest.raises(ConfigError, match=r"strip: .*positive definite"):
        ad.AppearanceModel.from_dict(bad, "x")
    with pytest.raises(ConfigError, match="schema"):
        ad.AppearanceModel.from_dict({**d, "schema": 99}, "x")
    (tmp_path / "b.json").write_text("{")
    with pytest.raises(ConfigError, match="not an appearance JSON"):
        ad.AppearanceModel.load(tmp_path / "b.json")


def test_perception_segments_the_unseen_food_only_with_the_model(scene, tmp_path):
    job, cam, m = scene["job"], scene["cam"], scene["model"]
    before = Perception(None, cam, None, appearance=[])
    m.save(ad.default_path(tmp_path, job.dlo.name))
    # a models folder's appearance-<strip>.json is found for that strip
    from vision.model_files import ABSENT
    after = Perception(tmp_path, cam, None, model_sha256={"regressor": ABSENT, "segmenter": ABSENT})
    assert after.appearance_for(job) is not None
    other = dataclasses.replace(job, dlo=dataclasses.replace(job.dlo, name="steak"))
    assert after.appearance_for(other) is None
    ok = 0
    for (img, _), nd in zip(scene["test"], scene["nodes"]):
        e0 = before.process(img, nd, job)
        assert not e0.ok
        e1 = after.process(img, nd, job)
        if e1.ok:
            ok += 1
            assert e1.timings.get("adapted") == 1.0
            assert e1.errors["shape"] < 0.003
    assert ok >= 3
    # never confidently wrong: no strip in the frame, only the scene; the model finds nothing usable
    empty = scene["renderer"].render(np.zeros((0, 3)), scene["nodes"][0].gripper, np.random.default_rng(9))[0]
    e = after.process(empty, scene["nodes"][0], job)
    assert not e.ok and e.timings.get("adapted") == 0.0


def _session(tmp_path, scene, with_load=True):
    from cell.session import SessionWriter
    from planning.job import job_to_dict

    job, cam, nd = scene["job"], scene["cam"], scene["load_node"]
    p = tmp_path / "s.mcap"
    prov = {"job": job_to_dict(job), "camera_model": cam.to_dict()}
    with SessionWriter(p, prov, flush_s=0.01) as w:
        for i, img in enumerate(scene["load"] if with_load else []):
            t = 1.0 + 0.1 * i
            ok, buf = cv2.imencode(".png", img)
            w.image(t, buf.tobytes(), "png", i)
            w.write("/vision/estimate", t, {"frame": i, "t": t, "planned_node": nd.to_json(), "confidence": 0.0,
                                            "reason": "no strip in view"})
        w.write("/cell/events", 2.0, {"kind": "length_measured", "t": 2.0, "planned_now": job.dlo.free_length})
    return p


def test_adapt_command_learns_from_a_session(scene, tmp_path, capsys):
    from cell.cli import main
    from cell.session import read_session
    from vision.adapt_load import session_views

    p = _session(tmp_path, scene)
    imgs, shapes, grips, idx = session_views(read_session(p))
    assert idx == [0, 1] and len(imgs) == 2
    out = tmp_path / "m" / "app.json"
    assert main(["adapt", str(p), "--out", str(out)]) == 0
    got = ad.AppearanceModel.load(out)
    assert got.ok and got.source == str(p)
    # the same frames (png: lossless) give the model learning at LOAD gave: the same strip on new frames
    for img, _ in scene["test"]:
        a, b = ad.smoothed(got, img) > 0, ad.smoothed(scene["model"], img) > 0
        assert (a & b).sum() / max(1, (a | b).sum()) > 0.95
    assert main(["adapt", str(p), "--models", str(tmp_path / "mm")]) == 0
    assert (tmp_path / "mm" / "appearance-salmon.json").is_file()
    capsys.readouterr()
    (tmp_path / "x").mkdir()
    assert main(["adapt", str(_session(tmp_path / "x", scene, with_load=False))]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no LOAD frames" in err[0]
    assert main(["adapt", str(tmp_path / "none.mcap")]) == 2
    assert main(["adapt", str(p), "--frames", "0"]) == 2


def test_replay_installs_the_recorded_model_at_its_time(scene):
    from vision.adapt_load import EVENT, recorded

    class Data:
        def topic(self, name):
            assert name == "/cell/events"
            return [(1.0, {"kind": "length_measured"}),
                    (2.5, {"kind": EVENT, "model": scene["model"].to_dict(), "used": True, "frames": [3, 4]}),
                    (3.0, {"kind": EVENT, "model": scene["model"].to_dict(), "used": False, "frames": []})]

    got = recorded(Data())
    assert [t for t, _ in got] == [2.5]
    np.testing.assert_array_equal(got[0][1].lut, scene["model"].lut)


class _Cell:
    """What vision.adapt_load.at_load uses of cell.runtime's CellRun, recording what it does."""

    def __init__(self, scene, models_dir, images, adapt=True):
        from types import SimpleNamespace

        from drivers.camera import Frame

        self.cfg = SimpleNamespace(perception=SimpleNamespace(adapt=adapt, models_dir=models_dir))
        self.installed, self.events, self.recorded = [], [], []
        self.p = SimpleNamespace(camera_model=scene["cam"], perception=SimpleNamespace(set_appearance=self.installed.append))
        self._start_node, self.job, self.realtime = scene["load_node"], scene["job"], False
        self._frames = [Frame(image=img, t=0.1 * (i + 1), index=40 + i) for i, img in enumerate(images)]
        self._t = 0.0
        self.clock = SimpleNamespace(now=lambda: self._t)

    def _tick(self):
        self._t += 0.05

    from cell.runtime import CellRun
    _fresh_frames = CellRun._fresh_frames      # the cell's own frame window, over this stand-in's clock
    del CellRun

    def _new_frame(self):
        return self._frames.pop(0) if self._frames else None      # a new frame each tick

    def _perceive(self, frame, node):
        return None, 0.0

    def _record_estimate(self, frame, node, est, dec, dt):
        self.recorded.append(int(frame.index))

    def _encode(self, image):
        return b"", image

    def _event(self, kind, **kw):
        self.events.append((kind, kw))


def test_at_load_records_installs_and_says_why_not(scene, tmp_path):
    from vision.adapt_load import EVENT, FAILED, at_load

    # a models folder's file is recorded first (replay installs what the session says), then LOAD's
    scene["model"].save(ad.default_path(tmp_path, "salmon"))
    cell = _Cell(scene, tmp_path, scene["load"])
    note = at_load(cell)
    assert "appearance learned from 2 frames" in note
    assert [k for k, _ in cell.events] == [EVENT, EVENT]
    assert cell.events[0][1]["file"].endswith("appearance-salmon.json")
    assert cell.events[1][1]["frames"] == [40, 41] and cell.events[1][1]["used"]
    assert cell.recorded == [40, 41]                 # the frames learned from are in the session
    assert len(cell.installed) == 1 and cell.installed[0] == cell.events[1][1]["model"]
    # no frame at LOAD: nothing installed, and the session says so
    cell = _Cell(scene, None, [])
    assert "not learned" in at_load(cell) and cell.events[-1][0] == FAILED and not cell.installed
    # perception.adapt false: nothing learned
    cell = _Cell(scene, None, scene["load"], adapt=False)
    assert at_load(cell) == "" and not cell.events and not cell.installed
    # frames of a scene the strip's colour: learned, not used, and why
    flat = [np.full_like(img, 100) for img in scene["load"]]
    cell = _Cell(scene, None, flat)
    note = at_load(cell)
    assert not cell.installed and cell.events[-1][0] in (EVENT, FAILED)
    assert "not" in note
