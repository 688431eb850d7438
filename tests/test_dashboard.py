"""The web dashboard (``service/static``) in a real browser: Debian's headless Chromium driven by
Playwright, against the real API, worker and Redis of the ``stack`` fixture, with API keys on.

Set ``MSLNET_UPDATE_SCREENSHOT=1`` to rewrite ``docs/dashboard.png`` (the README's picture).
"""

from __future__ import annotations

import io
import os
import re
import time
from pathlib import Path

import numpy as np
import pytest

CHROMIUM = Path("/usr/bin/chromium")
if not CHROMIUM.is_file():
    pytest.skip(
        "no /usr/bin/chromium: install Debian's chromium and chromium-driver to run the browser tests",
        allow_module_level=True,
    )

from PIL import Image  # noqa: E402
from playwright.sync_api import Page, expect, sync_playwright  # noqa: E402

from mslcore.training.synthetic import make_cloud  # noqa: E402
from tests.conftest import TEST_API_KEY, UPLOAD_LIMIT, VIEW_POINTS  # noqa: E402
from tests.service_fixtures import (  # noqa: E402
    ApiServer,
    WorkerProcess,
    generated_part,
    ply_bytes,
    read_ply_table,
    redis_settings,
    running,
    wait_for_job,
    wait_until,
)
from worker.storage import LocalStorage  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
BACKGROUND = np.array([0x10, 0x13, 0x18])  # the viewer's clear colour


@pytest.fixture(scope="module")
def browser():
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        yield browser
        browser.close()


@pytest.fixture()
def page(browser, stack):
    """A fresh browser profile on the dashboard, its API key typed in; collects console errors."""
    context = browser.new_context(viewport={"width": 1200, "height": 860}, accept_downloads=True)
    page = context.new_page()
    page.errors = []
    page.on("console", lambda m: page.errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda error: page.errors.append(f"uncaught: {error}"))
    page.goto(stack.api.url + "/")
    expect(page.locator("#auth-state")).to_contain_text("API key")
    page.fill("#api-key", TEST_API_KEY)
    page.press("#api-key", "Enter")
    expect(page.locator("#auth-state")).to_have_text("")
    yield page
    context.close()


#: the tiled stack's MSLNET_TILE_POINTS: a job of more points runs in tiles, each its own task
TILE_POINTS = 6_000


@pytest.fixture(scope="module")
def tiled(tmp_path_factory, model_path):
    """A second stack, open (no API keys), whose jobs above ``TILE_POINTS`` points run in tiles."""
    root = tmp_path_factory.mktemp("dashboard-tiled")
    redis, settings = redis_settings(
        root, model_path=model_path, queue="dashboard-tiled", tile_points=TILE_POINTS
    )
    worker, api = WorkerProcess(settings, root / "worker.log"), ApiServer(settings)
    with running(api, [worker], [redis]) as client:
        yield settings, worker, client, api.url


@pytest.fixture()
def tiled_page(browser, tiled):
    """The tiled stack's dashboard in a fresh profile; collects console errors."""
    context = browser.new_context(viewport={"width": 1200, "height": 860})
    page = context.new_page()
    page.errors = []
    page.on("console", lambda m: page.errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda error: page.errors.append(f"uncaught: {error}"))
    page.goto(tiled[3] + "/")
    expect(page.locator("#version")).not_to_be_empty()
    yield page
    context.close()


def no_console_errors(page: Page) -> None:
    assert page.errors == [], f"console errors: {page.errors}"


def upload(page: Page, name: str, data: bytes):
    page.set_input_files(
        "#file-input",
        files=[{"name": name, "mimeType": "application/octet-stream", "buffer": data}],
    )
    return page.locator(f'tr[data-name="{name}"]')


def pixels(png: bytes) -> tuple[float, float]:
    """(fraction of drawn pixels, fraction of sharp-coloured ones: orange to red) of a screenshot."""
    image = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    drawn = np.abs(image - BACKGROUND).sum(axis=-1) > 40
    sharp = (image[..., 0] > 200) & (image[..., 2] < 90) & (image[..., 0] - image[..., 2] > 150)
    return float(drawn.mean()), float(sharp.mean())


def canvas_shot(page: Page) -> bytes:
    """A screenshot of the canvas once the frame requested by the last change has been drawn."""
    page.evaluate(
        "() => new Promise(done => requestAnimationFrame(() => requestAnimationFrame(done)))"
    )
    return page.locator("#canvas").screenshot()


def expect_sharp_count(page: Page, count: int) -> None:
    expect(page.locator("#sharp-count")).to_have_attribute("data-count", str(count))


def expect_labelled_count(page: Page, count: int) -> None:
    """At the job's own threshold the viewer also shows how many points its labels mark."""
    expect(page.locator("#sharp-count")).to_have_attribute("data-labelled", str(count))


def sharp_count(page: Page) -> int:
    return int(page.locator("#sharp-count").get_attribute("data-count"))


def test_upload_watch_view_threshold_and_download(page, stack, tmp_path):
    cloud = make_cloud(3, n_points=VIEW_POINTS)  # drawn whole (larger jobs: a view, below)
    with stack.worker.frozen():  # the page must show the job waiting, however fast the worker
        row = upload(page, "shape-3.ply", ply_bytes(cloud.points))
        expect(row.locator(".state")).to_have_text("queued", timeout=10_000)

    # the progress bar climbs to done while the page polls (no reload)
    seen, deadline = [], time.monotonic() + 90
    while time.monotonic() < deadline:
        state = row.locator(".state").text_content(timeout=10_000)
        seen.append((state, row.locator("progress").evaluate("bar => bar.value")))
        if state in ("succeeded", "failed"):
            break
        time.sleep(0.1)
    assert seen[-1] == ("succeeded", 1), seen
    assert [p for _, p in seen] == sorted(p for _, p in seen), f"progress went back: {seen}"
    job_id = row.get_attribute("data-job-id")
    job = stack.client.get(f"/v1/jobs/{job_id}").json()
    assert job["name"] == "shape-3.ply" and job["n_points"] == len(cloud.points)
    expect(row.locator(".points")).to_contain_text(f"{job['n_sharp']:,} sharp")

    row.locator("button.view").click()
    expect(page.locator("#viewer-status")).to_have_text(f"{len(cloud.points):,} points")
    # the client counts points from the probabilities at the model's threshold, as the server
    # does before it drops specks; the labels (specks dropped) are the job's n_sharp
    assert job["n_sharp"] > 0
    slider = page.locator("#threshold")
    model_threshold = slider.input_value()
    above = cloud_sharpness(stack, job_id) >= np.float32(model_threshold)
    expect_sharp_count(page, int(above.sum()))
    expect_labelled_count(page, job["n_sharp"])
    drawn, sharp = pixels(canvas_shot(page))
    assert drawn > 0.02, f"the canvas looks blank ({drawn:.4f} of pixels drawn)"
    assert sharp > 0.0005, f"no sharp colour on the canvas ({sharp:.5f})"
    page.evaluate("window.scrollTo(0, 0)")
    shot = page.screenshot(path=str(tmp_path / "dashboard.png"), full_page=True)  # the artifact
    print(f"dashboard screenshot: {tmp_path / 'dashboard.png'}")
    if os.environ.get("MSLNET_UPDATE_SCREENSHOT"):
        (REPO / "docs" / "dashboard.png").write_bytes(shot)

    # the threshold slider recolours on the client and the shown count follows
    slider.focus()
    slider.press("Home")  # threshold 0: every point is sharp
    expect_sharp_count(page, len(cloud.points))
    drawn_all, sharp_all = pixels(canvas_shot(page))
    assert sharp_all > sharp * 1.5 and sharp_all > 0.5 * drawn_all
    slider.press("End")  # threshold 1
    expect(page.locator("#threshold-value")).to_have_text("1.000")
    assert sharp_count(page) < job["n_sharp"]
    expect(page.locator("#sharp-count")).to_have_attribute("data-labelled", "")
    for _ in range(20):
        slider.press("ArrowLeft")
    expect(page.locator("#threshold-value")).to_have_text("0.980")
    expect_sharp_count(page, int((cloud_sharpness(stack, job_id) >= 0.98).sum()))

    # only sharp points, bigger points
    slider.evaluate(
        "(el, value) => { el.value = value; el.dispatchEvent(new Event('input')); }",
        model_threshold,
    )
    expect_labelled_count(page, job["n_sharp"])
    page.check("#only-sharp")
    drawn_only, sharp_only = pixels(canvas_shot(page))
    assert drawn_only < drawn and sharp_only > 0
    page.locator("#point-size").evaluate(
        "el => { el.value = el.max; el.dispatchEvent(new Event('input')); }"
    )
    assert pixels(canvas_shot(page))[0] > drawn_only

    # downloads: the PLY holds every input point, labelled as the job says
    with page.expect_download() as info:
        page.click('button[data-format="ply"]')
    download = info.value
    assert download.suggested_filename == "shape-3.sharp.ply"
    _, table = read_ply_table(Path(download.path()).read_bytes())
    assert len(table) == len(cloud.points) == job["n_points"]
    assert int(table["sharp"].sum()) == job["n_sharp"]
    with page.expect_download() as info:
        page.click('button[data-format="json"]')
    assert info.value.suggested_filename == "shape-3.sharp.json"
    curl = page.locator("#curl").input_value()
    assert f"/v1/jobs/{job_id}/result?format=ply" in curl and "$MSLNET_API_KEY" in curl
    assert TEST_API_KEY not in curl

    # a reload keeps the key (local storage), the job list and the open viewer (#job=<id>)
    page.reload()
    expect(page.locator(f'tr[data-job-id="{job_id}"] .state')).to_have_text("succeeded")
    expect(page.locator("#viewer-status")).to_have_text(f"{len(cloud.points):,} points")
    assert page.locator("#api-key").input_value() == TEST_API_KEY
    no_console_errors(page)


def test_a_job_larger_than_the_view_is_drawn_as_its_view(page, stack):
    cloud = make_cloud(3, n_points=3 * VIEW_POINTS // 2)
    row = upload(page, "large-3.ply", ply_bytes(cloud.points))
    expect(row.locator(".state")).to_have_text("succeeded", timeout=90_000)
    job = stack.client.get(f"/v1/jobs/{row.get_attribute('data-job-id')}").json()
    row.locator("button.view").click()
    expect(page.locator("#viewer-status")).to_have_text(
        f"{VIEW_POINTS:,} of {len(cloud.points):,} points shown "
        "(sharp points first, then an even sample of the rest)"
    )
    expect_labelled_count(page, job["n_sharp"])  # every labelled point is among them
    assert pixels(canvas_shot(page))[1] > 0.0005
    no_console_errors(page)


def cloud_sharpness(stack, job_id: str) -> np.ndarray:
    _, table = read_ply_table(stack.client.get(f"/v1/jobs/{job_id}/result?format=ply").content)
    return table["sharpness"]


def test_failed_job_shows_its_reason(page, stack):
    # 60 points pass the upload checks but are too few for the network's neighbourhoods
    # (dropped on the page this time, not picked with the file input)
    points = np.random.default_rng(5).normal(size=(60, 3))
    dropped = page.evaluate_handle(
        "bytes => { const files = new DataTransfer();"
        " files.items.add(new File([new Uint8Array(bytes)], 'tiny.ply')); return files; }",
        list(ply_bytes(points)),
    )
    page.dispatch_event("#drop", "drop", {"dataTransfer": dropped})
    row = page.locator('tr[data-name="tiny.ply"]')
    expect(row.locator(".state")).to_have_text("failed", timeout=60_000)
    job = stack.client.get(f"/v1/jobs/{row.get_attribute('data-job-id')}").json()
    assert job["state"] == "failed"
    expect(row.locator(".error")).to_have_text(f"{job['error']['code']}: {job['error']['message']}")
    assert row.locator("button.view").is_hidden()
    # its bar is not left where the job stopped, as if it were still going
    expect(row.locator("progress")).to_be_hidden()
    no_console_errors(page)


def test_a_refused_upload_shows_the_problems_detail(page):
    # the API answers a problem document (400 truncated); the page shows its detail line
    upload(page, "cut.ply", ply_bytes(np.random.default_rng(6).normal(size=(900, 3)))[:-4000])
    expect(page.locator("#notice")).to_contain_text("cut.ply was refused: 'cut.ply'")
    expect(page.locator("#notice")).to_contain_text("truncated")
    # the browser logs the refused request itself; nothing else went wrong
    refused = "Failed to load resource: the server responded with a status of 400"
    assert all(error.startswith(refused) for error in page.errors), page.errors


def test_the_band_select_goes_with_the_upload(page, stack):
    page.select_option('select[name="band"]', "thin")
    # shape 5 has sharp edges (shape 4 is smooth: nothing to find there)
    row = upload(page, "thin-5.ply", ply_bytes(make_cloud(5, n_points=3000).points))
    expect(row.locator(".state")).to_have_text("succeeded", timeout=90_000)
    job = stack.client.get(f"/v1/jobs/{row.get_attribute('data-job-id')}").json()
    assert job["parameters"]["band"] == "thin" and job["n_sharp"] > 0
    expect(row.locator(".points")).to_contain_text(f"{job['n_sharp']:,} sharp (thin)")
    # the viewer starts at the threshold the job used: the thin band's
    row.locator("button.view").click()
    expect_labelled_count(page, job["n_sharp"])
    no_console_errors(page)


def test_deleted_jobs_disappear(page, stack):
    ids = []
    for seed in (11, 12):
        data = ply_bytes(make_cloud(seed, n_points=1500).points)
        response = stack.client.post("/v1/jobs", files={"file": (f"del-{seed}.ply", data)})
        assert response.status_code == 202, response.text
        ids.append(response.json()["id"])
    for job_id in ids:
        assert wait_for_job(stack.client, job_id)["state"] == "succeeded"
    rows = [page.locator(f'tr[data-job-id="{job_id}"]') for job_id in ids]
    expect(rows[1].locator(".state")).to_have_text("succeeded", timeout=10_000)

    # deleted from the page (two clicks: "delete", then "sure?")
    rows[0].locator("button.delete").click()
    rows[0].locator("button.delete", has_text="sure?").click()
    expect(rows[0]).to_have_count(0)
    assert stack.client.get(f"/v1/jobs/{ids[0]}").status_code == 404

    # deleted by someone else while it is open in the viewer
    rows[1].locator("button.view").click()
    expect(page.locator("#viewer-status")).to_have_text("1,500 points")
    assert stack.client.delete(f"/v1/jobs/{ids[1]}").status_code == 204
    expect(rows[1]).to_have_count(0, timeout=10_000)
    expect(page.locator("#viewer")).to_be_hidden()
    expect(page.locator("#notice")).to_contain_text("deleted")
    no_console_errors(page)


MILLION_POINTS = """async (n) => {
  const app = await import('/static/app.js');  // the page's own module instance
  const header = 'ply\\nformat binary_little_endian 1.0\\ncomment mslnet threshold=0.65\\n' +
    `element vertex ${n}\\nproperty float x\\nproperty float y\\nproperty float z\\n` +
    'property float nx\\nproperty float ny\\nproperty float nz\\nproperty uchar sharp\\n' +
    'property float sharpness\\nend_header\\n';
  const head = new TextEncoder().encode(header), stride = 29;
  const buffer = new ArrayBuffer(head.length + n * stride), data = new DataView(buffer, head.length);
  new Uint8Array(buffer).set(head);
  for (let i = 0, at = 0; i < n; i++, at += stride) {  // a sphere, sharp around its equator
    const z = 2 * ((i * 0.618034) % 1) - 1, phi = i * 2.399963, r = Math.sqrt(1 - z * z);
    data.setFloat32(at, r * Math.cos(phi), true);
    data.setFloat32(at + 4, r * Math.sin(phi), true);
    data.setFloat32(at + 8, z, true);
    data.setFloat32(at + 25, Math.max(0, 1 - 8 * Math.abs(z)), true);
  }
  let t = performance.now();
  const cloud = app.parsePly(buffer);
  const parse = performance.now() - t;
  document.querySelector('#viewer').hidden = false;
  app.showCloud(cloud);
  const gl = app.view.renderer.getContext(), pixel = new Uint8Array(4), frames = [];
  for (let k = 0; k < 5; k++) {
    t = performance.now();
    app.view.camera.position.applyAxisAngle(app.view.camera.up, 0.2);
    app.view.camera.lookAt(0, 0, 0);
    app.view.renderer.render(app.view.scene, app.view.camera);
    gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, pixel);  // waits for the frame
    frames.push(performance.now() - t);
  }
  const t2 = performance.now();
  document.querySelector('#threshold').value = 0.3;
  document.querySelector('#threshold').dispatchEvent(new Event('input'));
  return { parse, frames, recolour: performance.now() - t2, calls: app.view.renderer.info.render.calls,
           count: cloud.count, shown: document.querySelector('#sharp-count').dataset.count };
}"""


def test_a_million_points_parse_and_draw_in_one_call(page):
    result = page.evaluate(MILLION_POINTS, 1_000_000)
    print(f"1M points: parse {result['parse']:.0f} ms, frames {result['frames']} ms (software GL)")
    assert result["count"] == 1_000_000 and result["calls"] == 1
    assert int(result["shown"]) > 0
    assert result["parse"] < 3000 and result["recolour"] < 500
    no_console_errors(page)


def test_the_api_docs_render_from_our_own_files(browser, stack):
    """``/docs`` under its Content-Security-Policy: Swagger UI from ``/static``, the schema
    (OpenAPI 3.1) rendered, an operation tried out; no request leaves the origin and nothing
    is refused (a CSP refusal is a console error)."""
    context = browser.new_context()
    page = context.new_page()
    errors, hosts = [], set()
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda error: errors.append(f"uncaught: {error}"))
    page.on("request", lambda request: hosts.add(request.url.split("/")[2]))
    page.goto(stack.api.url + "/docs")
    expect(page.locator(".information-container .title")).to_contain_text("mslnet")
    page.locator("#operations-default-info_v1_info_get .opblock-summary").click()
    page.locator("button.try-out__btn").click()
    page.locator("button.execute").click()
    expect(page.locator(".responses-wrapper .live-responses-table")).to_contain_text(
        "input_formats"
    )
    context.close()
    assert errors == [], errors
    assert hosts == {stack.api.url.split("/")[2]}, hosts


def test_curves_are_drawn_over_the_cloud_and_offered_for_download(page, stack):
    page.check('input[name="curves"]')
    row = upload(page, "curves-5.ply", ply_bytes(make_cloud(5, n_points=6000).points))
    expect(row.locator(".state")).to_have_text("succeeded", timeout=90_000)
    job_id = row.get_attribute("data-job-id")
    curves = stack.client.get(f"/v1/jobs/{job_id}/curves").json()["curves"]
    assert curves
    row.locator("button.view").click()
    legend = page.locator("#curves-legend")
    expect(legend).to_have_attribute("data-drawn", str(len(curves)))
    expect(page.locator("#viewer-status")).to_contain_text(f"{len(curves)} curves")
    for kind in {c["kind"] for c in curves}:
        count = sum(c["kind"] == kind for c in curves)
        expect(legend.locator(f'[data-kind="{kind}"]')).to_have_attribute("data-count", str(count))
    # the toggle takes the lines off the canvas: fewer drawn pixels once they are hidden
    page.check("#only-sharp")
    with_lines = pixels(canvas_shot(page))[0]
    page.uncheck("#show-curves")
    expect(legend).to_have_attribute("data-drawn", "0")
    assert pixels(canvas_shot(page))[0] < with_lines
    with page.expect_download() as info:
        page.click('button[data-curves="dxf"]')
    assert info.value.suggested_filename == "curves-5.curves.dxf"
    import ezdxf

    doc = ezdxf.readfile(info.value.path())
    assert len(doc.modelspace().query("POLYLINE")) == len(curves)
    no_console_errors(page)


def test_a_job_without_curves_shows_none(page, stack):
    row = upload(page, "plain-5.ply", ply_bytes(make_cloud(5, n_points=3000).points))
    expect(row.locator(".state")).to_have_text("succeeded", timeout=90_000)
    row.locator("button.view").click()
    expect(page.locator("#viewer-status")).to_have_text("3,000 points")
    assert page.locator("#curves-legend").is_hidden()
    assert page.locator("#curve-downloads").is_hidden()
    no_console_errors(page)


def test_a_tiled_job_counts_its_tiles_while_they_run(tiled_page, tiled):
    """Its progress moves only when a tile ends: the stage cell says how many of how many."""
    page, (settings, worker, client, _) = tiled_page, tiled
    row = upload(page, "tiled-3.ply", ply_bytes(generated_part(4 * TILE_POINTS, seed=3)))
    expect(row).to_have_attribute("data-job-id", re.compile(r"^[0-9a-f]+$"), timeout=30_000)
    job_id = row.get_attribute("data-job-id")
    lock = LocalStorage(settings.data_dir).job_dir(job_id) / "job.lock"

    def in_tiles():
        job = client.get(f"/v1/jobs/{job_id}").json()
        return job["stage"] == "tiles" and job["tiles"]["done"] >= 1

    wait_until(in_tiles, 120, interval=0.02, what="a tile to end")
    with worker.frozen(job_lock=lock):  # the count holds still while the page shows it
        job = client.get(f"/v1/jobs/{job_id}").json()
        tiles = job["tiles"]
        assert job["stage"] == "tiles" and 1 <= tiles["done"] < tiles["total"], job
        expect(row.locator(".stage")).to_have_text(f"tiles {tiles['done']} of {tiles['total']}")
        percent = f"{round(100 * job['progress'])}%"
        expect(row.locator("progress")).to_have_attribute("title", percent)
    expect(row.locator(".state")).to_have_text("succeeded", timeout=120_000)
    expect(row.locator(".stage")).to_have_text("")
    no_console_errors(page)


def test_a_file_larger_than_the_server_takes_is_refused_before_it_is_sent(page):
    """``/v1/info``'s ``max_upload_bytes`` is checked on the page: no upload, one line at once."""
    posts = []
    page.on("request", lambda r: posts.append(r.url) if r.method == "POST" else None)
    size = UPLOAD_LIMIT + 2**20
    upload(page, "too-big.ply", b"ply\n" + bytes(size - 4))
    expect(page.locator("#notice")).to_contain_text(
        "too-big.ply was not sent: it is 5.0 MiB, and this server takes files of at most 4.0 MiB"
    )
    assert page.locator("tr.uploading").count() == 0
    assert posts == [], posts
    no_console_errors(page)


def throttle_uploads(page: Page, bytes_per_second: float):
    """Chromium's network emulation: the page's uploads go at ``bytes_per_second``."""
    cdp = page.context.new_cdp_session(page)
    cdp.send("Network.enable")
    conditions = {"offline": False, "latency": 0, "downloadThroughput": -1}
    cdp.send(
        "Network.emulateNetworkConditions", {**conditions, "uploadThroughput": bytes_per_second}
    )
    return cdp


def test_an_upload_says_how_much_is_sent_stays_on_top_and_can_be_cancelled(page, stack):
    job_id = stack.client.post(
        "/v1/jobs", files={"file": ("listed.ply", ply_bytes(make_cloud(3, n_points=1500).points))}
    ).json()["id"]
    assert wait_for_job(stack.client, job_id)["state"] == "succeeded"
    expect(page.locator(f'tr[data-job-id="{job_id}"]')).to_have_count(1, timeout=10_000)
    listed = stack.client.get("/v1/jobs").json()["total"]

    throttle_uploads(page, 150_000)  # 3 MiB: about 20 s
    data = ply_bytes(np.random.default_rng(7).normal(size=(262_000, 3)))
    upload(page, "slow.ply", data)
    row = page.locator("tr.uploading")
    expect(row.locator(".state")).to_have_text(re.compile(r"^uploading [1-9]\d?% of 3\.0 MiB$"))
    # the job list polls on; the upload's row stays above the jobs, where it was put
    with page.expect_response(lambda r: "/v1/jobs?" in r.url, timeout=15_000):
        pass
    rows = page.locator("#jobs tbody tr")
    assert rows.first.get_attribute("class") == "uploading"
    assert rows.nth(1).get_attribute("data-job-id")

    row.locator("button.cancel").click()
    expect(row).to_have_count(0)
    expect(page.locator("#notice")).to_contain_text("slow.ply: upload cancelled; no job was made")
    time.sleep(1)
    assert stack.client.get("/v1/jobs").json()["total"] == listed
    no_console_errors(page)


def test_files_refused_together_are_each_named_and_the_notice_can_be_dismissed(page):
    good = ply_bytes(np.random.default_rng(8).normal(size=(900, 3)))
    page.set_input_files(
        "#file-input",
        files=[
            {"name": "notes.txt", "mimeType": "text/plain", "buffer": b"not a cloud\n" * 50},
            {"name": "cut.ply", "mimeType": "application/octet-stream", "buffer": good[:-4000]},
        ],
    )
    notice = page.locator("#notice")
    expect(notice).to_contain_text("notes.txt was refused: ")
    expect(notice).to_contain_text("cut.ply was refused: 'cut.ply'")
    expect(page.locator("#notice-lines > div")).to_have_count(2)
    # an upload stopped meanwhile is said beside them, not instead of them
    throttle_uploads(page, 100_000)
    upload(page, "stopped.ply", good * 100)
    page.locator("tr.uploading button.cancel").click()
    expect(notice).to_contain_text("stopped.ply: upload cancelled")
    expect(page.locator("#notice-lines > div")).to_have_count(3)
    expect(notice).to_have_class("error")
    page.click("#notice-close")
    expect(notice).to_be_hidden()
    refused = "Failed to load resource: the server responded with a status of "
    assert all(error.startswith(refused) for error in page.errors), page.errors


def test_outliers_are_grey_can_be_hidden_and_do_not_frame_the_view(page, stack):
    """A scan's strays (a few points far off, as a scanner's stray returns) are the job's
    outliers: the viewer frames the cloud without them, greys them and hides them on request."""
    part = make_cloud(5, n_points=6000).points
    extent = float(np.ptp(part, axis=0).max())
    far = np.random.default_rng(9).normal(size=(12, 3))
    far = part.mean(axis=0) + 40 * extent * far / np.linalg.norm(far, axis=1, keepdims=True)
    row = upload(page, "strays-5.ply", ply_bytes(np.concatenate([part, far])))
    expect(row.locator(".state")).to_have_text("succeeded", timeout=90_000)
    job = stack.client.get(f"/v1/jobs/{row.get_attribute('data-job-id')}").json()
    assert job["n_outliers"] >= len(far), job
    expect(row.locator(".points")).to_contain_text(f"{job['n_outliers']:,} outliers")
    row.locator("button.view").click()
    outliers = page.locator("#outlier-count")
    expect(outliers).to_have_attribute("data-count", str(job["n_outliers"]))
    # framed on the inliers, the part fills the canvas as it does without its strays
    drawn, _ = pixels(canvas_shot(page))
    assert drawn > 0.02, f"the part is a speck ({drawn:.4f} of pixels drawn): framed on the strays"
    grey = page.locator("#canvas").screenshot()
    page.check("#hide-outliers")
    expect(outliers).to_have_attribute("data-hidden", "1")
    assert pixels(canvas_shot(page))[0] <= pixels(grey)[0]
    no_console_errors(page)


def test_a_download_with_a_key_says_how_much_has_come(page, stack):
    """With keys the page fetches the file itself: its button counts the bytes and takes no
    second click until the file is saved."""
    row = upload(page, "fetched-3.ply", ply_bytes(make_cloud(3, n_points=6000).points))
    expect(row.locator(".state")).to_have_text("succeeded", timeout=90_000)
    row.locator("button.view").click()
    expect(page.locator("#viewer-status")).to_have_text("6,000 points")
    cdp = page.context.new_cdp_session(page)
    cdp.send("Network.enable")
    conditions = {"offline": False, "latency": 0, "uploadThroughput": -1}
    cdp.send("Network.emulateNetworkConditions", {**conditions, "downloadThroughput": 40_000})
    button = page.locator('button[data-format="ply"]')
    with page.expect_download(timeout=30_000) as info:
        button.click()
        expect(button).to_have_text(re.compile(r"^PLY [1-9]\d?% of 0\.2 MiB$"))
        expect(button).to_be_disabled()
    _, table = read_ply_table(Path(info.value.path()).read_bytes())
    assert len(table) == 6000 and info.value.suggested_filename == "fetched-3.sharp.ply"
    expect(button).to_have_text("PLY")
    expect(button).to_be_enabled()
    no_console_errors(page)


def test_a_download_from_a_server_without_keys_is_the_browsers_own(tiled_page):
    """No key to send: a plain link, streamed to disk by the browser (not held in the page)."""
    page, kinds = tiled_page, []  # the methods of the page's own requests for the file
    page.on("request", lambda r: kinds.append(r.method) if "/result" in r.url else None)
    row = upload(page, "linked-5.ply", ply_bytes(make_cloud(5, n_points=3000).points))
    expect(row.locator(".state")).to_have_text("succeeded", timeout=90_000)
    row.locator("button.view").click()
    expect(page.locator("#viewer-status")).to_have_text("3,000 points")
    with page.expect_download() as info:
        page.click('button[data-format="npz"]')
    assert info.value.suggested_filename == "linked-5.sharp.npz"
    assert len(np.load(info.value.path())["sharp"]) == 3000
    assert kinds == ["HEAD"], kinds  # the page fetched none of the file itself
    no_console_errors(page)


def test_jobs_past_the_first_two_hundred_are_listed_on_request(tiled_page, tiled):
    """The list shows the newest 200 and says how many more there are; each click adds 200."""
    page, (_, worker, client, url) = tiled_page, tiled
    old = client.post(
        "/v1/jobs", files={"file": ("old-5.ply", ply_bytes(make_cloud(5, n_points=2000).points))}
    )
    assert wait_for_job(client, old.json()["id"])["state"] == "succeeded"
    data = ply_bytes(np.random.default_rng(10).normal(size=(60, 3)))
    with worker.frozen():  # cancelled while queued: the worker runs none of them
        ids = [
            client.post("/v1/jobs", files={"file": (f"many-{i}.ply", data)}).json()["id"]
            for i in range(205)
        ]
        for job_id in ids:
            assert client.post(f"/v1/jobs/{job_id}/cancel").status_code == 202
    total = client.get("/v1/jobs?limit=1").json()["total"]
    assert total >= 205
    page.reload()
    expect(page.locator("#jobs-total")).to_have_text(f"({total})")
    rows = page.locator("#job-rows tr")
    expect(rows).to_have_count(200)
    more = page.locator("#jobs-more")
    expect(more).to_contain_text(f"200 of {total} shown")
    more.locator("button").click()
    expect(rows).to_have_count(min(total, 400))
    expect(page.locator(f'tr[data-job-id="{ids[0]}"] .state')).to_have_text("cancelled")
    if total <= 400:
        expect(more).to_be_hidden()
    # a link to a job past the first 200 (#job=<id>) opens it, as one to a newer job does
    page.goto(f"{url}/#job={old.json()['id']}")
    page.reload()  # a new hash alone does not load the page again
    expect(page.locator("#viewer-status")).to_have_text("2,000 points")
    no_console_errors(page)


def test_the_viewer_says_how_much_of_the_view_has_come(page, stack):
    """A large job's view is tens of MB: the status counts it in, not a bare 'loading…'."""
    row = upload(page, "slow-view-3.ply", ply_bytes(make_cloud(3, n_points=6000).points))
    expect(row.locator(".state")).to_have_text("succeeded", timeout=90_000)
    cdp = page.context.new_cdp_session(page)
    cdp.send("Network.enable")
    conditions = {"offline": False, "latency": 0, "uploadThroughput": -1}
    cdp.send("Network.emulateNetworkConditions", {**conditions, "downloadThroughput": 40_000})
    row.locator("button.view").click()
    status = page.locator("#viewer-status")
    expect(status).to_have_text(re.compile(r"^loading [1-9]\d?% of 0\.2 MiB$"))
    expect(status).to_have_text("6,000 points", timeout=30_000)
    assert pixels(canvas_shot(page))[0] > 0.02
    no_console_errors(page)
