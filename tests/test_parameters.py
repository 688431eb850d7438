"""A job's parameters are declared once (``worker.jobs.JobParameters``) and every one reaches
what it sets: the detection's config, or the outputs."""

from __future__ import annotations

import dataclasses
import typing

import pytest

from mslcore.config import DetectConfig
from service.schemas import JobParametersIn
from tests.service_fixtures import cube_points, ply_bytes, wait_for_job
from worker.jobs import OUTPUT_OPTIONS, JobParameters, JobRecord
from worker.runner import JobRunner
from worker.settings import Settings

DETECT_FIELDS = {f.name for f in dataclasses.fields(DetectConfig)}


def other_value(name: str):
    """A valid value of parameter ``name`` that is not DetectConfig's default."""
    field = JobParameters.model_fields[name]
    default = getattr(DetectConfig(), name, None)
    choices = [a for a in typing.get_args(field.annotation) if a is not type(None)]
    literal = next((c for c in choices if typing.get_origin(c) is typing.Literal), None)
    if literal is not None:
        return next(v for v in typing.get_args(literal) if v != default)
    kind = choices[0] if choices else field.annotation
    low = next((m.ge for m in field.metadata if hasattr(m, "ge")), 0)
    if kind is bool:
        return not default
    if kind is float:
        above = next((m.gt for m in field.metadata if hasattr(m, "gt")), None)
        return 0.42 if above is None else above + 1.25
    return max(low, 7) + 1000 if low > 100 else max(low, 7)


def test_every_parameter_is_a_detection_setting_or_an_output_option():
    names = set(JobParameters.model_fields)
    assert names <= DETECT_FIELDS | set(OUTPUT_OPTIONS), names - DETECT_FIELDS
    assert set(OUTPUT_OPTIONS) <= names
    # the API's form is the same declaration plus the job's own fields
    assert issubclass(JobParametersIn, JobParameters)
    assert set(JobParametersIn.model_fields) - names == {"name", "callback_url"}


@pytest.mark.parametrize("name", sorted(set(JobParameters.model_fields) - set(OUTPUT_OPTIONS)))
def test_each_detection_parameter_reaches_the_config(name, tmp_path):
    value = other_value(name)
    record = JobRecord(
        id="0" * 32,
        created_at=0.0,
        input_format="ply",
        input_filename="a.ply",
        parameters=JobParameters(**{name: value}),
    )
    runner = JobRunner(Settings(data_dir=tmp_path), storage=None)
    assert getattr(runner.config_for(record), name) == value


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
