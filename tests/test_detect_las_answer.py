"""``POST /v1/detect?format=las`` (or ``Accept: application/vnd.las``) asks the job for a LAS
result: a LAS upload is answered as LAS, and any other upload is refused at once with 422
``unsupported_output``. Before, the job ran and the answer was 404 ``format_unavailable`` ("no
las result ...; available: json, npz, ply"), for LAS uploads too."""

from __future__ import annotations

import warnings

import laspy
import pytest

from tests.io_files import cube_points, las_file
from tests.service_fixtures import wired_app
from worker.runner import JobRunner
from worker.settings import Settings
from worker.storage import LocalStorage

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient


@pytest.fixture()
def service(tmp_path):
    settings = Settings(
        data_dir=tmp_path / "app",
        broker_url="filesystem://",
        housekeeping_interval=3600,
        detect_wait=0.2,  # no worker here: the answer is 202 with the job, run below
    )
    storage = LocalStorage(tmp_path / "data")
    client = TestClient(wired_app(settings, storage))
    yield client, settings, storage
    client.close()


@pytest.fixture(scope="module")
def las(tmp_path_factory):
    points, _ = cube_points(3000, 0)
    return las_file(tmp_path_factory.mktemp("las") / "part.las", points).read_bytes()


@pytest.mark.parametrize(
    "ask", [{"params": {"format": "las"}}, {"headers": {"Accept": "application/vnd.las"}}]
)
def test_a_las_answer_asked_of_detect_is_written(service, las, ask, tmp_path):
    client, settings, storage = service
    response = client.post("/v1/detect", files={"file": ("part.las", las)}, **ask)
    assert response.status_code == 202, response.text
    job = response.json()
    assert job["parameters"]["output_format"] == "las"
    JobRunner(settings, storage).run(job["id"], me="here:1")
    result = client.get(f"/v1/jobs/{job['id']}/result", params={"format": "las"})
    assert result.status_code == 200, result.text
    (tmp_path / "out.las").write_bytes(result.content)
    assert len(laspy.read(tmp_path / "out.las").points) == 3000


@pytest.mark.parametrize("fmt", ["las", "laz"])
def test_a_las_answer_of_another_format_is_refused_before_the_job(service, fmt):
    client, _, storage = service
    points, _ = cube_points(3000, 0)
    body = "\n".join(" ".join(f"{v:.6f}" for v in p) for p in points).encode()
    response = client.post("/v1/detect", files={"file": ("part.xyz", body)}, params={"format": fmt})
    assert response.status_code == 422, response.text
    assert response.json()["code"] == "unsupported_output"
    assert client.get("/v1/jobs").json()["total"] == 0


def test_a_las_job_gives_a_las_result_when_asked_and_says_how_when_not(service, las, tmp_path):
    """README's job flow: ``-F output_format=las`` gives ``result?format=las``, every record of the
    upload in order; a job submitted without it answers 404 saying which parameter writes one
    (it said only "available: json, npz, ply")."""
    client, settings, storage = service
    plain = client.post("/v1/jobs", files={"file": ("scan.las", las)}).json()
    asked = client.post(
        "/v1/jobs", files={"file": ("scan.las", las)}, data={"output_format": "las"}
    ).json()
    for job in (plain, asked):
        JobRunner(settings, storage).run(job["id"], me="here:1")

    missing = client.get(f"/v1/jobs/{plain['id']}/result", params={"format": "las"})
    assert missing.status_code == 404 and missing.json()["code"] == "format_unavailable"
    assert "output_format=las" in missing.json()["detail"]
    result = client.get(f"/v1/jobs/{asked['id']}/result", params={"format": "las"})
    assert result.status_code == 200, result.text
    assert 'filename="scan.sharp.las"' in result.headers["content-disposition"]
    (tmp_path / "in.las").write_bytes(las)
    (tmp_path / "out.las").write_bytes(result.content)
    source, out = laspy.read(tmp_path / "in.las"), laspy.read(tmp_path / "out.las")
    for name in ("X", "Y", "Z", "intensity"):
        assert (out[name] == source[name]).all()
