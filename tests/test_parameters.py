"""Each detection option is declared once, as a ``DetectConfig`` field with its ``Option``
(``mslcore.config.OPTIONS``), and every surface follows it: ``DetectConfig`` checks its bounds and
choices, ``mslnet detect`` has its flags, a job (``worker.jobs.JobParameters``) its parameter,
``/docs`` its description, and every value set reaches the config."""

from __future__ import annotations

import dataclasses
import warnings

import pytest
from pydantic import ValidationError

from mslcore.cli import build_parser
from mslcore.cli.detect import detect_config
from mslcore.config import OPTIONS, PREVIEW_MIN_POINTS, DetectConfig, Option
from service.jobs import _parameters
from service.schemas import JobParametersIn
from tests.service_fixtures import cube_points, ply_bytes, wait_for_job
from worker.jobs import OUTPUT_OPTIONS, JobParameters, JobRecord
from worker.runner import JobRunner
from worker.settings import Settings

DETECT_FIELDS = {f.name for f in dataclasses.fields(DetectConfig)}
API = sorted(name for name, o in OPTIONS.items() if o.api)
CLI = sorted(name for name, o in OPTIONS.items() if o.cli)


def other_value(declared: Option):
    """A value the option allows that is not its default."""
    if declared.choices is not None:
        return next(v for v in declared.choices if v != declared.default)
    if declared.kind is bool:
        return not declared.default
    if declared.kind is str:
        return "elsewhere.pt"
    low = next((b for b in (declared.ge, declared.gt) if b is not None), 0)
    value = low + 0.42 if declared.kind is float else max(int(low), 7) * 2
    assert value != declared.default
    return value


def refused_values(declared: Option) -> list:
    """Values just outside what the option allows."""
    refused = ["not-a-choice"] if declared.choices is not None else []
    if declared.ge is not None:
        refused.append(declared.ge - (0.01 if declared.kind is float else 1))
    if declared.gt is not None:
        refused.append(declared.gt)
    if declared.le is not None:
        refused.append(declared.le + (0.01 if declared.kind is float else 1))
    return refused


def detect_parser():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    return sub.choices["detect"]


# -- one declaration ---------------------------------------------------------------------------
def test_every_field_is_declared_with_an_option():
    assert list(OPTIONS) == [f.name for f in dataclasses.fields(DetectConfig)]
    for name, declared in OPTIONS.items():
        assert declared.help and not declared.help.endswith("."), name
        assert declared.optional == (declared.none is not None), name  # None says what it means
        if declared.cli or declared.api:
            assert declared.kind in (int, float, str, bool), name  # what argparse and forms parse


@pytest.mark.parametrize("name", sorted(n for n, o in OPTIONS.items() if refused_values(o)))
def test_the_config_checks_the_declared_bounds_and_choices(name):
    declared = OPTIONS[name]
    DetectConfig(
        **{name: other_value(declared) if declared.kind is not tuple else declared.default}
    )
    for value in refused_values(declared):
        bad = (value,) if declared.kind is tuple else value
        with pytest.raises(ValueError, match=name):
            DetectConfig(**{name: bad})
        if declared.api:
            with pytest.raises(ValidationError):
                JobParameters(**{name: value})


# -- the API -----------------------------------------------------------------------------------
def test_every_api_option_is_a_job_parameter_and_nothing_else_is():
    names = set(JobParameters.model_fields)
    assert names - set(OUTPUT_OPTIONS) == set(API), "JobParameters must be DetectConfig's api=True"
    assert set(OUTPUT_OPTIONS) <= names and not set(OUTPUT_OPTIONS) & DETECT_FIELDS
    # the API's form is the same declaration plus the job's own fields
    assert issubclass(JobParametersIn, JobParameters)
    assert set(JobParametersIn.model_fields) - names == {"name", "callback_url"}


@pytest.mark.parametrize("name", [n for n in API if OPTIONS[n].kind is float])
@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_a_float_parameter_that_is_not_finite_is_refused_as_such(name, value):
    with pytest.raises(ValidationError, match="finite number"):
        JobParameters(**{name: value})


def test_the_openapi_schema_shows_each_options_help_bounds_and_choices(tmp_path):
    from service.app import create_app

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from fastapi.testclient import TestClient
    app = create_app(Settings(data_dir=tmp_path, broker_url="filesystem://"))
    schema = TestClient(app).get("/openapi.json").json()
    body = schema["paths"]["/v1/jobs"]["post"]["requestBody"]["content"]
    form = body["multipart/form-data"]["schema"]["properties"]
    record = schema["components"]["schemas"]["JobParameters"]["properties"]
    for name in API:
        declared = OPTIONS[name]
        for where in (form, record):
            prop = where[name]
            assert prop["description"].startswith(declared.help), name
            assert declared.default_text in prop["description"], name
            value = next(p for p in prop["anyOf"] if p.get("type") != "null")
            assert value.get("enum") == (list(declared.choices) if declared.choices else None)
            assert value.get("minimum") == declared.ge, name
            assert value.get("exclusiveMinimum") == declared.gt, name
            assert value.get("maximum") == declared.le, name


@pytest.mark.parametrize("name", API)
def test_each_api_option_reaches_the_config(name, tmp_path):
    """As a form sends it (a string), through the API's model, the job record and the worker."""
    value = other_value(OPTIONS[name])
    sent = _parameters({name: str(value).lower() if isinstance(value, bool) else str(value)})
    record = JobRecord(
        id="0" * 32,
        created_at=0.0,
        input_format="ply",
        input_filename="a.ply",
        parameters=JobParameters(**sent.model_dump(exclude={"name", "callback_url"})),
    )
    record = JobRecord.model_validate_json(record.model_dump_json())  # as storage keeps it
    runner = JobRunner(Settings(data_dir=tmp_path), storage=None)
    assert getattr(runner.config_for(record), name) == value


# -- the CLI -----------------------------------------------------------------------------------
def test_every_cli_option_has_its_flags_and_no_flag_is_declared_by_hand():
    actions = {a.dest: a for a in detect_parser()._actions}
    for name in CLI:
        declared = OPTIONS[name]
        assert name in actions, f"DetectConfig.{name} has cli flags but mslnet detect lacks them"
        negated = [f"--no-{flag[2:]}" for flag in declared.cli] if declared.kind is bool else []
        assert actions[name].option_strings == list(declared.cli) + negated
        assert actions[name].default == declared.default
        assert (actions[name].help or "").startswith(declared.help.replace("%", "%%")), name
    by_hand = (set(actions) & DETECT_FIELDS) - set(CLI)
    assert not by_hand, f"detect options for DetectConfig fields not declared there: {by_hand}"


@pytest.mark.parametrize("name, flag", [(name, flag) for name in CLI for flag in OPTIONS[name].cli])
def test_each_cli_option_reaches_the_config(name, flag):
    value = other_value(OPTIONS[name])
    if OPTIONS[name].kind is bool:  # --flag sets True, --no-flag False
        given = [flag if value else f"--no-{flag[2:]}"]
    else:
        given = [flag, str(value)]
    args = detect_parser().parse_args(["in.ply", "-o", "out.ply", *given])
    config = detect_config(args)
    assert getattr(config, name) == value
    untouched = detect_config(detect_parser().parse_args(["in.ply", "-o", "out.ply"]))
    assert untouched == DetectConfig()  # every default is DetectConfig's


@pytest.mark.parametrize("name", sorted(n for n in CLI if refused_values(OPTIONS[n])))
def test_the_cli_refuses_what_the_config_refuses(name, capsys):
    for value in refused_values(OPTIONS[name]):
        with pytest.raises(SystemExit) as caught:
            detect_parser().parse_args(
                ["in.ply", "-o", "out.ply", OPTIONS[name].cli[0], str(value)]
            )
        assert caught.value.code == 2
        assert OPTIONS[name].cli[0] in capsys.readouterr().err


def test_outlier_ratio_off_keeps_every_point():
    for word in ("off", "OFF", "none"):
        args = detect_parser().parse_args(["in.ply", "-o", "o.ply", "--outlier-ratio", word])
        assert detect_config(args).outlier_ratio is None
    assert "off: every point kept" in detect_parser().format_help()


# -- end to end --------------------------------------------------------------------------------
def test_the_smallest_preview_allowed_can_be_described(tmp_path, client):
    """A preview's declared minimum is one the shipped model can describe (more points than its
    largest neighbourhood, after the simplification's margin); a smaller one is refused at the
    door naming it: 16 to 96 used to pass and always fail later, too_few_points."""
    import subprocess
    import sys

    from mslcore.model import load_model

    assert PREVIEW_MIN_POINTS > 1.1 * max(load_model().config.scales)
    source = tmp_path / "part.ply"
    source.write_bytes(ply_bytes(cube_points(3_000, seed=31)))

    def preview(n):
        command = [sys.executable, "-m", "mslcore.cli", "detect", source, "-o", tmp_path / "o.ply"]
        return subprocess.run(
            [*map(str, command), "--preview", str(n), "-q"],
            capture_output=True,
            text=True,
            timeout=300,
        )

    assert preview(PREVIEW_MIN_POINTS).returncode == 0
    small = preview(96)
    assert small.returncode == 2 and f">= {PREVIEW_MIN_POINTS}" in small.stderr.splitlines()[-1]
    answer = client.post(
        "/v1/jobs", files={"file": ("p.ply", source.read_bytes())}, data={"target_points": "96"}
    )
    assert answer.status_code == 422 and str(PREVIEW_MIN_POINTS) in answer.text, answer.text


def test_parameters_sent_over_http_shape_the_result(client):
    sent = {"threshold": "0.42", "band": "thin", "min_feature_points": "5", "target_points": "400"}
    body = ply_bytes(cube_points(900, seed=30))
    job = client.post("/v1/jobs", files={"file": ("p.ply", body)}, data=sent).json()
    job = wait_for_job(client, job["id"])
    assert job["state"] == "succeeded", job
    assert job["parameters"]["threshold"] == 0.42 and job["parameters"]["band"] == "thin"
    summary = client.get(job["links"]["result_json"]).json()
    assert summary["threshold"] == pytest.approx(0.42) and summary["band"] == "thin"
    assert summary["min_feature_points"] == 5
    assert summary["network_points"] is not None and summary["network_points"] < 900


def test_a_service_point_limit_above_mslcores_reaches_every_reader(tmp_path, monkeypatch):
    from mslcore import io
    from service.app import create_app

    monkeypatch.setattr(io.cloud, "MAX_POINTS", io.MAX_POINTS)  # restored after the test
    create_app(Settings(data_dir=tmp_path, broker_url="filesystem://", max_points=150_000_000))
    assert io.cloud.MAX_POINTS == 150_000_000  # the API's header checks
    JobRunner(Settings(data_dir=tmp_path, max_points=200_000_000), storage=None)
    assert io.cloud.MAX_POINTS == 200_000_000  # the worker's reads
    # below mslcore's own limit the API refuses larger uploads itself (too_many_points)
    JobRunner(Settings(data_dir=tmp_path), storage=None)
    assert io.cloud.MAX_POINTS == io.MAX_POINTS
