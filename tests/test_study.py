"""The study driver: steps run in order with their vars, a step whose output exists is skipped, a
failing step stops the study naming its log, and a malformed study file fails before anything runs."""

import sys
from pathlib import Path

import pytest

from ivlr_gym.cli import main
from ivlr_gym.study import Study, StudyError


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_steps_run_in_order_and_a_made_output_is_skipped(tmp_path):
    out = tmp_path / "out.txt"
    py = sys.executable
    study = write(
        tmp_path / "s.yaml",
        f"""
study: demo
logs: {tmp_path}/logs
vars: {{out: {out}}}
steps:
  - name: first
    run: {py} -c "open('{{out}}', 'a').write('1')"
    creates: {tmp_path}/never
  - name: second
    run: {py} -c "open('{{out}}', 'a').write('2')"
    creates: {tmp_path}/made
""",
    )
    assert Study.load(study).run(echo=lambda _: None) == ["first", "second"]
    assert out.read_text() == "12"
    (tmp_path / "made").write_text("")
    assert Study.load(study).run(echo=lambda _: None) == ["first"]  # second's output exists
    assert Study.load(study).run(["second"], dry_run=True, echo=lambda _: None) == []
    assert (tmp_path / "logs" / "first.log").exists()


def test_a_failing_step_stops_the_study_and_names_its_log(tmp_path):
    study = write(
        tmp_path / "s.yaml",
        f"""
study: demo
logs: {tmp_path}/logs
steps:
  - name: broken
    run: {sys.executable} -c "import sys; print('the reason'); sys.exit(3)"
  - name: after
    run: {sys.executable} -c "open('{tmp_path}/after', 'w')"
""",
    )
    with pytest.raises(StudyError, match=r"'broken' exited with 3.*broken.log(.|\n)*the reason"):
        Study.load(study).run(echo=lambda _: None)
    assert not (tmp_path / "after").exists()
    assert main(["study", "run", str(study), "--only", "broken"]) == 1


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("study: x\nstep: []\n", "no setting 'step'. Did you mean 'steps'"),
        ("study: x\nsteps:\n  - name: a\n    run: echo {nope}\n", "uses {nope}, which vars does not define"),
        ("study: x\nsteps: [\n", "not valid YAML"),
        ("study: x\nsteps:\n  - {name: a, run: echo}\n  - {name: a, run: echo}\n", "step names repeat"),
        ("study: x\nsteps:\n  - {name: a, rnu: echo}\n", "no setting 'rnu'. Did you mean 'run'"),
        ("steps:\n  - {name: a, run: echo}\n", "missing 'study'"),
    ],
)
def test_a_malformed_study_file_is_named_before_anything_runs(tmp_path, text, match):
    with pytest.raises(StudyError, match=match):
        Study.load(write(tmp_path / "s.yaml", text))


def test_the_suite_study_file_loads():
    study = Study.load(Path(__file__).parents[1] / "studies/libero_long_suite/study.yaml")
    assert {"collect", "train-full", "eval-full-foreign"} <= {s.name for s in study.steps}
    with pytest.raises(StudyError, match="did you mean 'train-full'"):
        study.select(["train-ful"])
