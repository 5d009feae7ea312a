"""Bad input: one clear message naming file and field, exit status 2, nothing written."""
from __future__ import annotations

import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import TOY_PIPELINE, make_tiny_survey
from lampflow.cli import main
from lampflow.errors import PipelineError
from lampflow.pipeline import load_pipeline


def run_cli(survey: Path, capsys, *extra):
    code = main(["--pipeline", str(TOY_PIPELINE), "run", str(survey), "--scheduler", "sync", "--quiet", *extra])
    return code, capsys.readouterr().err


def edit(survey: Path, old: str, new: str) -> None:
    text = survey.read_text()
    assert old in text
    survey.write_text(text.replace(old, new))


CASES = {
    "bad_yaml": (lambda s: s.write_text("name: [unclosed\nframes: {video: x}\n"), "survey.yaml:", None),
    "not_a_mapping": (lambda s: s.write_text("- a\n- b\n"), "survey.yaml", "mapping"),
    "missing_frames": (lambda s: edit(s, "frames: {video: frames.mp4, stride: 1, t0: 0.0}\n", ""), "'frames'",
                       "required"),
    "missing_poses": (lambda s: edit(s, "poses: poses.tum\n", ""), "'poses'", "required"),
    "wrong_type_stride": (lambda s: edit(s, "stride: 1", "stride: two"), "'frames.stride'", "integer"),
    "wrong_type_extrinsic": (lambda s: edit(s, "extrinsic: [0.1, 0.0, 0.05, 0.0, 0.0, 0.0, 1.0]", "extrinsic: 3"),
                             "'camera.extrinsic'", "7 numbers"),
    "unknown_field": (lambda s: edit(s, "poses: poses.tum\n", "poses: poses.tum\nposes_file: x\n"), "'poses_file'",
                      "did you mean 'poses'"),
    "unknown_param": (lambda s: s.write_text(s.read_text() + "params: {brightness: {gian: 2.0}}\n"),
                      "'params.brightness.gian'", "did you mean 'gain'"),
    "unknown_stage_param": (lambda s: s.write_text(s.read_text() + "params: {brightnes: {gain: 2.0}}\n"),
                            "'params.brightnes'", "did you mean 'brightness'"),
    "param_wrong_type": (lambda s: s.write_text(s.read_text() + "params: {brightness: {gain: 1e-3}}\n"),
                         "'params.brightness.gain'", "1.0e-3"),
    "missing_video": (lambda s: (s.parent / "frames.mp4").unlink(), "'frames.video'", "does not exist"),
    "video_wont_open": (lambda s: (s.parent / "frames.mp4").write_bytes(b"this is not a video" * 100),
                        "'frames.video'", "cannot open video"),
    "missing_intrinsics": (lambda s: (s.parent / "camera.yaml").unlink(), "'camera.intrinsics'", "does not exist"),
    "bad_intrinsics": (lambda s: (s.parent / "camera.yaml").write_text("%YAML:1.0\n---\nimage_width: 64\n"),
                       "camera.yaml", "camera_matrix"),
    "pose_malformed_line": (lambda s: open(s.parent / "poses.tum", "a").write("1.0 2.0 3.0\n"), "poses.tum:", "8 values"),
    "pose_not_increasing": (lambda s: open(s.parent / "poses.tum", "a").write("0.1 0 0 0 0 0 0 1\n"), "poses.tum:",
                            "strictly increase"),
    "missing_note_source": (lambda s: edit(s, "note: note.txt", "note: nowhere.txt"), "'note'", "does not exist"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_survey_exits_2_naming_file_and_field(tmp_path, capsys, case):
    survey = make_tiny_survey(tmp_path / "s", n_frames=12)
    mutate, where, what = CASES[case]
    mutate(survey)
    code, err = run_cli(survey, capsys)
    assert code == 2, err
    assert err.count("\n") == 1, err            # one message
    assert where in err, err
    if what:
        assert what in err, err
    assert not (survey.parent / "cache").exists()   # nothing written
    assert not (survey.parent / "reports").exists()


def test_pose_gap_is_an_error_unless_skipped(tmp_path, capsys):
    survey = make_tiny_survey(tmp_path / "g", n_frames=90, pose_gap=(0.6, 2.2))
    code, err = run_cli(survey, capsys)
    assert code == 2 and "poses.tum:" in err and "gap of" in err and "on_gap" in err
    assert not (survey.parent / "cache").exists()
    edit(survey, "poses: poses.tum", "poses: {file: poses.tum, on_gap: skip}")
    code, err = run_cli(survey, capsys)
    assert code == 0, err
    out = main(["--pipeline", str(TOY_PIPELINE), "status", str(survey), "--json"])
    import json
    st = json.loads(capsys.readouterr().out)
    assert out == 0
    skipped = st["frames"]["skipped_by_reason"]
    assert skipped.get("pose_gap", 0) > 0       # counted, not silent
    assert st["frames"]["skipped"] == sum(skipped.values())


def test_corrupt_image_frames_are_skipped_and_counted(tmp_path, capsys):
    survey = make_tiny_survey(tmp_path / "i", n_frames=12)
    frames = survey.parent / "frames"
    frames.mkdir()
    for i in range(12):
        cv2.imwrite(str(frames / f"f{i:03d}.png"), np.full((48, 64), 10 * i, np.uint8))
    (frames / "f005.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    edit(survey, "frames: {video: frames.mp4, stride: 1, t0: 0.0}", "frames: {images: 'frames/*.png', fps: 30}")
    code, err = run_cli(survey, capsys)
    out = capsys.readouterr()
    assert code == 0, err
    import json
    main(["--pipeline", str(TOY_PIPELINE), "status", str(survey), "--json"])
    st = json.loads(capsys.readouterr().out)
    assert st["frames"]["skipped_by_reason"] == {"undecodable": 1}
    summary = json.loads((survey.parent / "reports" / "summary.json").read_text())
    assert summary["rows"] == 11


def _write_pipeline(tmp_path, body: str) -> Path:
    p = tmp_path / "pipeline.yaml"
    p.write_text(textwrap.dedent(body))
    (tmp_path / "toy_stages.py").write_text((TOY_PIPELINE.parent / "toy_stages.py").read_text())
    return p


def test_pipeline_cycle_is_an_error(tmp_path):
    p = _write_pipeline(tmp_path, """
        stages:
          a: {function: "toy_stages:brightness", granularity: per_frame, inputs: {x: b.out}, outputs: {out: parquet}}
          b: {function: "toy_stages:brightness", granularity: per_frame, inputs: {x: a.out}, outputs: {out: parquet}}
    """)
    with pytest.raises(PipelineError, match="cycle"):
        load_pipeline(p)


def test_pipeline_unknown_input_is_an_error(tmp_path):
    p = _write_pipeline(tmp_path, """
        stages:
          a: {function: "toy_stages:brightness", granularity: per_frame, inputs: {x: source.fram}, outputs: {out: parquet}}
    """)
    with pytest.raises(PipelineError, match="unknown source 'fram'.*did you mean 'frame'"):
        load_pipeline(p)


def test_pipeline_missing_function_is_an_error(tmp_path):
    p = _write_pipeline(tmp_path, """
        stages:
          a: {function: "toy_stages:no_such_function", granularity: global, outputs: {out: parquet}}
    """)
    with pytest.raises(PipelineError, match="no function 'no_such_function'"):
        load_pipeline(p)


def test_pipeline_checks_stage_functions_without_running_their_modules(tmp_path):
    """Loading a pipeline reads the stage modules' source: a warm rerun imports only what it runs."""
    (tmp_path / "lazy_stages.py").write_text(textwrap.dedent("""
        import pathlib
        pathlib.Path(__file__).with_name("imported.txt").write_text("yes")
        from toy_stages import brightness as shine
        def count(params):
            return {}
    """))
    p = _write_pipeline(tmp_path, """
        stages:
          a: {function: "lazy_stages:count", granularity: global, outputs: {out: parquet}}
          b: {function: "lazy_stages:shine", granularity: global, outputs: {out: parquet}}
    """)
    pipe = load_pipeline(p)
    assert pipe.code_digest("a") == pipe.code_digest("b")      # both hash lazy_stages.py
    assert not (tmp_path / "imported.txt").exists()
    assert pipe.stages["a"].load_function()(params={}) == {} and (tmp_path / "imported.txt").exists()
    p.write_text(p.read_text().replace("lazy_stages:shine", "lazy_stages:glow"))
    with pytest.raises(PipelineError, match="no function 'glow'"):
        load_pipeline(p)
    p.write_text(p.read_text().replace("lazy_stages:glow", "no_such_module:glow"))
    with pytest.raises(PipelineError, match="cannot import module 'no_such_module'"):
        load_pipeline(p)


def test_shipped_pipeline_loads():
    pipe = load_pipeline(Path(__file__).resolve().parent.parent / "pipeline.yaml")
    assert "templates" in pipe.stages
