"""The web page in a real headless browser (Debian's chromium + chromium-driver, driven by Selenium) against a real
`hoi stack up` stack: submit through the form, watch the job through its events stream, the result and 3D views,
a rejected upload, the page with API keys on, and `hoi view`. Screenshots go to a temporary directory (printed).

Skipped, with the reason, when chromium, chromedriver or selenium is missing (`.ci/run` installs the browser when
it can). About 2-3 minutes in all, most of it the job's 3D training and the browser's start.
"""
import io
import json
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from local_stack import hoi_view, running_stack
from hoi.eval.consistency import SelfConsistency

REDIS_DB = 10  # this module's own database on a shared Redis (test_service uses 13, the benchmark 14)
RECON = {"iterations": 15, "crop": 32, "sample_fps": 7.5, "hull_points": 300}  # seconds, not minutes, of training


def _find(*names):
    return next((p for p in map(shutil.which, names) if p), None)


CHROMIUM = _find("chromium", "chromium-browser", "google-chrome")
CHROMEDRIVER = _find("chromedriver")
try:
    import selenium  # noqa: F401
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select, WebDriverWait
except ImportError:
    selenium = None

_missing = [what for what, ok in (("chromium", CHROMIUM), ("chromedriver (chromium-driver)", CHROMEDRIVER),
                                  ("selenium (pip install -e '.[test]')", selenium)) if not ok]
if _missing:
    reason = "no " + ", no ".join(_missing) + ": `apt-get install -y chromium chromium-driver` (.ci/run tries)"
    print(f"tests/service/test_web.py skipped: {reason}", file=sys.stderr)
    pytest.skip(reason, allow_module_level=True)


def _hoi(*args, env=None, timeout=240):
    return subprocess.run([sys.executable, "-m", "hoi.cli", *args], env={**os.environ, **(env or {})},
                          capture_output=True, text=True, timeout=timeout)


# -- fixtures --------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def shots():
    """Outside pytest's own temporary tree, which other pytest runs on the machine prune; never committed."""
    d = Path(tempfile.mkdtemp(prefix="hoi-web-screenshots-"))
    print(f"\nscreenshots: {d}")
    return d


@pytest.fixture(scope="module")
def local_run(tiny_seq, tmp_path_factory):
    """`hoi run` on the same input: its manifest's self-consistency score, and an output for `hoi view`."""
    from hoi.amodal.pipeline import run_sequence

    out = tmp_path_factory.mktemp("web-local") / "out"
    run_sequence(tiny_seq, out)
    return out


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    with running_stack(tmp_path_factory, "web-stack", REDIS_DB, {"HOI_MAX_UPLOAD_MB": "20"}) as st:
        yield st


@pytest.fixture(scope="module")
def seq_archive(tiny_seq, tmp_path_factory):
    assert (tiny_seq / "camera.json").is_file()  # the synthetic sequence has its camera: the job trains a splat
    path = tmp_path_factory.mktemp("web-upload") / "tiny.tar.gz"
    with tarfile.open(path, "w:gz") as t:
        t.add(tiny_seq, arcname="tiny")
    return path


@pytest.fixture(scope="module")
def browser():
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    profile = tempfile.mkdtemp(prefix="hoi-chromium-")
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 f"--user-data-dir={profile}", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--window-size=1400,1100"):
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    driver.set_script_timeout(60)
    yield driver
    driver.quit()
    shutil.rmtree(profile, ignore_errors=True)


# -- helpers ---------------------------------------------------------------------------------------------------
def _wait(driver, condition, timeout=30, what="condition"):
    try:
        return WebDriverWait(driver, timeout, poll_frequency=0.2).until(lambda d: condition(d))
    except Exception:
        raise AssertionError(f"timed out after {timeout}s waiting for {what}; page says: "
                             f"{driver.find_element(By.TAG_NAME, 'body').text[:2000]}") from None


def _console_errors(driver, allow=()):
    """The console's SEVERE entries since the last call, less those naming one of `allow`."""
    return [e for e in driver.get_log("browser")
            if e["level"] == "SEVERE" and not any(a in e["message"] for a in allow)]


def _shot(driver, shots, name):
    path = shots / f"{name}.png"
    driver.save_screenshot(str(path))
    return path


READBACK = """
const c = document.querySelector(arguments[0]);
const t = document.createElement('canvas'); t.width = 240; t.height = Math.round(240 * c.height / c.width);
const x = t.getContext('2d'); x.drawImage(c, 0, 0, t.width, t.height);
const d = x.getImageData(0, 0, t.width, t.height).data;
const prev = window.__readback; let drawn = 0, changed = 0;
for (let i = 0; i < d.length; i += 4) {
  if (d[i + 3] > 8) drawn++;
  if (prev && prev.length === d.length && (Math.abs(prev[i] - d[i]) + Math.abs(prev[i+1] - d[i+1])
      + Math.abs(prev[i+2] - d[i+2]) + Math.abs(prev[i+3] - d[i+3])) > 24) changed++;
}
window.__readback = d;
return {drawn: drawn, changed: prev ? changed : -1, pixels: t.width * t.height};
"""


def _readback(driver, selector):
    """Pixels of a canvas read back: how many are drawn (not the clear colour), how many changed since last time."""
    return driver.execute_script(READBACK, selector)


def _changed_within(driver, selector, enough, seconds=15):
    """The pixels of a canvas that changed, summed over read-backs until they are `enough` or `seconds` pass: a
    machine busy with other tests draws later, not differently."""
    deadline, changed = time.time() + seconds, 0
    while True:
        time.sleep(0.3)
        last = _readback(driver, selector)
        changed += last["changed"]
        if changed > enough * last["pixels"] or time.time() > deadline:
            return {**last, "changed": changed}


def _check_3d(driver, shots, name):
    """The viewer shows the splat; still while the turntable is off; a drag turns it."""
    _wait(driver, lambda d: d.find_element(By.ID, "splat-canvas").get_attribute("data-splats"), 60, "the splat to load")
    n = int(driver.find_element(By.ID, "splat-canvas").get_attribute("data-splats"))
    assert n > 0 and "splats" in driver.find_element(By.ID, "splat-bar").text
    turntable = driver.find_element(By.ID, "turntable")
    assert turntable.is_selected()  # autoplay on load
    _readback(driver, "#splat-canvas")
    moving = _changed_within(driver, "#splat-canvas", 0)
    assert moving["changed"] > 0, "the turntable does not turn"
    turntable.click()
    deadline = time.time() + 10
    while True:  # still once the last sort has landed
        time.sleep(0.4)
        still = _readback(driver, "#splat-canvas")
        if still["changed"] == 0 or time.time() > deadline:
            break
    assert still["changed"] == 0, "the view changes with the turntable off and nobody touching it"
    assert still["drawn"] > 0.01 * still["pixels"], f"the splat covers almost nothing: {still}"
    _shot(driver, shots, f"{name}-before-drag")
    canvas = driver.find_element(By.ID, "splat-canvas")
    ActionChains(driver).move_to_element(canvas).click_and_hold().move_by_offset(140, 40).release().perform()
    turned = _changed_within(driver, "#splat-canvas", 0.005)
    assert turned["drawn"] > 0.01 * turned["pixels"]
    assert turned["changed"] > 0.005 * turned["pixels"], f"dragging did not turn the view: {turned}"
    _shot(driver, shots, f"{name}-after-drag")


def _check_result(driver, shots, name, frames):
    """Both sides show frame 0, the overlay tints the input, playing moves both sides together."""
    _wait(driver, lambda d: d.find_element(By.ID, "frame-completed").get_attribute("data-frame") == "0", 60,
          "the first frame of the player")
    assert driver.find_element(By.ID, "frame-label").text == f"frame 1 / {frames}"
    base = _readback(driver, "#frame-input")
    assert base["drawn"] == base["pixels"]  # the input frame is there (it comes from /v1/jobs/{id}/input/frames/0)
    Select(driver.find_element(By.ID, "overlay")).select_by_value("occlusion")
    time.sleep(0.5)
    assert _readback(driver, "#frame-input")["changed"] > 0, "the M_occlusion overlay changed nothing"
    _shot(driver, shots, f"{name}-result-overlay")
    driver.find_element(By.ID, "play").click()
    _wait(driver, lambda d: d.find_element(By.ID, "frame-completed").get_attribute("data-frame") not in ("0", None),
          10, "the player to advance")
    driver.find_element(By.ID, "play").click()  # pause
    time.sleep(0.3)
    a = driver.find_element(By.ID, "frame-input").get_attribute("data-frame")
    assert a == driver.find_element(By.ID, "frame-completed").get_attribute("data-frame")  # in sync
    rows = {r.find_element(By.TAG_NAME, "th").text: r.find_element(By.TAG_NAME, "td").text
            for r in driver.find_elements(By.CSS_SELECTOR, "#figures tr")}
    return rows


# -- tests -----------------------------------------------------------------------------------------------------
def _fresh(driver):
    """A blank page and an empty console log: what a test checks is its own."""
    driver.get("about:blank")
    driver.get_log("browser")
    return driver


def test_submit_watch_result_and_3d(stack, browser, seq_archive, shots):
    d = _fresh(browser)
    d.get(stack.gateway_url + "/#/submit")
    _wait(d, lambda d: d.find_element(By.ID, "view-submit").is_displayed(), what="the submit view")
    d.find_element(By.ID, "archive").send_keys(str(seq_archive))
    d.find_element(By.CSS_SELECTOR, "#advanced summary").click()
    d.find_element(By.ID, "chunk-size").send_keys("8")
    Select(d.find_element(By.ID, "recon")).select_by_value("on")
    d.find_element(By.ID, "recon-fields").send_keys(json.dumps(RECON))
    _shot(d, shots, "1-submit")
    d.find_element(By.ID, "submit-button").click()
    _wait(d, lambda d: d.execute_script("return location.hash").startswith("#/jobs/"), 60, "the job page")
    job_id = d.execute_script("return location.hash").split("/")[2]
    _wait(d, lambda d: d.find_element(By.ID, "job-state").text in ("queued", "running"), 20, "the first event")
    _shot(d, shots, "2-progress")
    _wait(d, lambda d: d.find_element(By.ID, "job-state").text in ("succeeded", "failed", "cancelled"), 240,
          "the job to end")
    _shot(d, shots, "3-succeeded")
    assert d.find_element(By.ID, "job-state").text == "succeeded", d.find_element(By.ID, "job-error").text
    # it was watched through the events stream: one request to it, several events, and no polling of the job
    live = d.find_element(By.ID, "job-live").text
    assert "the events stream ended after" in live and int(live.split("after ")[1].split()[0]) >= 2, live
    urls = d.execute_script("return performance.getEntriesByType('resource').map(e => e.name)")
    assert sum(u.endswith(f"/v1/jobs/{job_id}/events") for u in urls) == 1
    assert not [u for u in urls if u.endswith(f"/v1/jobs/{job_id}")]
    stages = d.find_elements(By.CSS_SELECTOR, "#stages .stage")
    assert [s.get_attribute("data-stage") for s in stages] == ["flow", "memory", "masking", "inpainting", "reconstruction"]
    assert "15 / 15 frame pairs" in stages[0].text and all("16 / 16 frames" in s.text for s in stages[1:])
    assert not d.find_element(By.ID, "cancel").is_displayed()

    # result: the figures are the manifest's; its self-consistency score is the one of the job's own completed
    # frames (test_service checks those equal `hoi run`'s, so the two scores are the same)
    rows = _check_result(d, shots, "4", 16)
    arts = {a["name"]: a for a in httpx.get(f"{stack.gateway_url}/v1/jobs/{job_id}/artifacts").json()["artifacts"]}
    manifest = httpx.get(arts["manifest.json"]["url"]).json()
    own = SelfConsistency()
    with tarfile.open(fileobj=io.BytesIO(httpx.get(arts["completed.tar"]["url"]).content)) as t:
        for m in sorted(t.getmembers(), key=lambda m: m.name):
            png = np.frombuffer(t.extractfile(m).read(), np.uint8)
            own.add(cv2.cvtColor(cv2.imdecode(png, cv2.IMREAD_UNCHANGED), cv2.COLOR_BGRA2RGBA))
    score = manifest["self_consistency"]
    assert score == own.result() and score["pairs"] == 15 and score["warp_err"] > 0
    shown = next(v for k, v in rows.items() if k.startswith("self-consistency"))
    assert shown.startswith(f"{score['warp_err']:.2f} over 15 consecutive pairs"), shown
    assert rows["frames"] == "16"
    downloads = {r.find_elements(By.TAG_NAME, "td")[0].text: r.find_elements(By.TAG_NAME, "td")[1].text
                 for r in d.find_elements(By.CSS_SELECTOR, "#downloads tbody tr")}
    assert set(downloads) == set(arts)  # every artifact, each with its size
    assert {"completed.tar", "masks.tar", "completed.mp4", "manifest.json", "object.splat", "object.ply"} <= set(downloads)
    assert downloads["object.splat"] == (f"{arts['object.splat']['size'] / 1024:.1f} KB"
                                         if arts["object.splat"]["size"] >= 1024 else f"{arts['object.splat']['size']} B")

    # 3D: the splat through its presigned URL (another origin: the bucket's CORS lets the page read it)
    d.find_element(By.ID, "tab-3d").click()
    _check_3d(d, shots, "5-3d")
    assert _console_errors(d) == []


def test_cors_on_presigned_urls(stack):
    """What the browser relies on above, at the HTTP level: S3 answers a preflight and a GET from the page's origin
    with that origin allowed (moto applies the bucket's CORS rule that `hoi stack up` set)."""
    rules = stack.store().client.get_bucket_cors(Bucket="hoi")["CORSRules"]
    assert rules and rules[0]["AllowedOrigins"] == ["*"] and "GET" in rules[0]["AllowedMethods"]
    url, _ = stack.store().presign("jobs/none/manifest.json")
    pre = httpx.options(url, headers={"Origin": stack.gateway_url, "Access-Control-Request-Method": "GET"})
    assert pre.status_code == 200 and pre.headers["access-control-allow-origin"] in ("*", stack.gateway_url)
    assert "GET" in pre.headers["access-control-allow-methods"]


def test_events_stream_over_http(stack, seq_archive):
    """What the page reads, as a script would: events while the job runs (each the JSON of GET /v1/jobs/{id}, sent
    when it changed), the last one terminal, then the stream ends; a finished job gives one event; an unknown
    job is a 404 before any stream; the route is in the OpenAPI."""
    url = stack.gateway_url
    r = httpx.post(url + "/v1/jobs", files={"archive": ("tiny.tar.gz", seq_archive.read_bytes())},
                   data={"chunk_size": "4", "reconstruction": "false"}, timeout=60)
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]

    def events():
        out = []
        with httpx.stream("GET", f"{url}/v1/jobs/{job_id}/events", timeout=120) as s:
            assert s.headers["content-type"].startswith("text/event-stream")
            for line in s.iter_lines():
                if line.startswith("data: "):
                    out.append((time.monotonic(), json.loads(line[6:])))
        return out

    live = events()
    assert len(live) >= 2 and live[-1][1]["state"] == "succeeded"
    assert all(e[1]["state"] not in ("succeeded", "failed", "cancelled") for e in live[:-1])
    assert all(a[1] != b[1] for a, b in zip(live, live[1:]))  # sent when something changed, not on a clock
    assert [json.dumps(e[1], sort_keys=True) for e in live[-1:]] == \
        [json.dumps(httpx.get(f"{url}/v1/jobs/{job_id}").json(), sort_keys=True)]
    done = events()
    assert len(done) == 1 and done[0][1] == live[-1][1]
    assert httpx.get(f"{url}/v1/jobs/{'0' * 32}/events").status_code == 404
    assert "/v1/jobs/{job_id}/events" in httpx.get(url + "/openapi.json").json()["paths"]


def test_cancel_from_the_job_page(stack, browser, seq_archive, shots):
    """A job with a long 3D training, cancelled with the page's button: the state turns cancelled live, the
    stream ends, and the gateway agrees."""
    r = httpx.post(stack.gateway_url + "/v1/jobs", files={"archive": ("tiny.tar.gz", seq_archive.read_bytes())},
                   data={"chunk_size": "8", "reconstruction": json.dumps({**RECON, "iterations": 5000})}, timeout=60)
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    d = _fresh(browser)
    d.get(f"{stack.gateway_url}/#/jobs/{job_id}")
    _wait(d, lambda d: d.find_element(By.ID, "cancel").is_displayed(), 30, "the cancel button")
    d.find_element(By.ID, "cancel").click()
    _wait(d, lambda d: d.find_element(By.ID, "job-state").text == "cancelled", 30, "the cancelled state")
    _wait(d, lambda d: "the events stream ended" in d.find_element(By.ID, "job-live").text, 30, "the stream's end")
    _shot(d, shots, "6-cancelled")
    assert not d.find_element(By.ID, "cancel").is_displayed()
    assert httpx.get(f"{stack.gateway_url}/v1/jobs/{job_id}").json()["state"] == "cancelled"
    assert _console_errors(d) == []


def test_rejected_upload_shows_the_gateways_message(stack, browser, tiny_seq, tmp_path, shots):
    bad = tmp_path / "bad"
    shutil.copytree(tiny_seq, bad)
    (bad / "meta.json").write_text(json.dumps({"fps": 30}))  # no prompt
    archive = io.BytesIO()
    with tarfile.open(fileobj=archive, mode="w:gz") as t:
        t.add(bad, arcname="bad")
    d = _fresh(browser)
    expected = httpx.post(stack.gateway_url + "/v1/jobs", files={"archive": ("bad.tar.gz", archive.getvalue())},
                          timeout=60)
    assert expected.status_code == 422
    d.get(stack.gateway_url + "/#/submit")
    _wait(d, lambda d: d.find_element(By.ID, "view-submit").is_displayed(), what="the submit view")
    # dropped on the drop zone, as a user drags a file onto it (a DataTransfer carrying the archive's bytes)
    d.execute_script("""
        const bytes = Uint8Array.from(atob(arguments[0]), c => c.charCodeAt(0));
        const dt = new DataTransfer();
        dt.items.add(new File([bytes], 'bad.tar.gz', {type: 'application/gzip'}));
        document.querySelector('#drop-archive').dispatchEvent(new DragEvent('drop', {dataTransfer: dt, bubbles: true}));
    """, __import__("base64").b64encode(archive.getvalue()).decode())
    assert "bad.tar.gz" in d.find_element(By.ID, "archive-chosen").text
    d.find_element(By.ID, "submit-button").click()
    _wait(d, lambda d: d.find_element(By.ID, "submit-error").is_displayed(), 60, "the error")
    _shot(d, shots, "7-rejected")
    shown = d.find_element(By.ID, "submit-error").text
    assert shown == expected.json()["detail"] and "prompt" in shown, shown
    # the one console entry: the browser's own note of the 422 answer to the upload
    assert _console_errors(d, allow=("/v1/jobs - Failed to load resource: the server responded with a status of 422",)) == []


@contextmanager
def _second_gateway(stack, env, log_path):
    """Another gateway on the stack's Redis and S3 with its own settings (env); yields its URL."""
    from services.stack import free_port

    port = free_port()
    log = log_path.open("wb")
    gw = subprocess.Popen([sys.executable, "-m", "uvicorn", "services.gateway.app:app", "--host", "127.0.0.1", "--port",
                           str(port), "--log-level", "warning"], env={**os.environ, **stack.env, **env}, stdout=log,
                          stderr=subprocess.STDOUT, start_new_session=True)
    try:
        url = f"http://127.0.0.1:{port}"
        deadline = time.time() + 60
        while True:
            try:
                if httpx.get(url + "/healthz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.time() < deadline, "the second gateway did not start"
            time.sleep(0.3)
        yield url
    finally:
        os.killpg(gw.pid, 15)
        gw.wait(20)
        log.close()


def test_the_page_sends_the_api_key(stack, browser, shots, tmp_path, multi_job):
    """A second gateway on the same Redis and S3 with keys on: without a key the page says so; with the key it
    saved, its requests (the event stream's included) are let through and see only that tenant's jobs."""
    env = {**os.environ, **stack.env, "HOI_AUTH": "on"}
    key = _hoi("keys", "create", f"web{os.getpid()}", env=env)
    assert key.returncode == 0, key.stderr
    key = key.stdout.strip().splitlines()[-1]  # the key is the last line it prints
    with _second_gateway(stack, {"HOI_AUTH": "on"}, tmp_path / "gateway-auth.log") as url:
        # the stream and the input frames check ownership as GET /v1/jobs/{id} does: another tenant's job is a
        # 404 with this key, and without a key the answer is 401
        other = multi_job["id"]  # the tenant 'local''s
        auth = {"Authorization": f"Bearer {key}"}
        for path in (f"/v1/jobs/{other}", f"/v1/jobs/{other}/events", f"/v1/jobs/{other}/input/frames/0"):
            assert httpx.get(url + path, headers=auth).status_code == 404, path
            assert httpx.get(url + path).status_code == 401, path
        d = _fresh(browser)
        d.get(url + "/#/jobs")
        _wait(d, lambda d: d.find_element(By.ID, "notice").is_displayed(), 20, "the missing-key notice")
        assert "API key" in d.find_element(By.ID, "notice").text
        _shot(d, shots, "8-no-key")
        d.find_element(By.ID, "api-key").send_keys(key)
        d.find_element(By.CSS_SELECTOR, "#key-form button").click()
        _wait(d, lambda d: not d.find_element(By.ID, "notice").is_displayed(), 20, "the notice to go")
        time.sleep(2.5)  # the jobs list, read with the key (its first read and the next poll): a 401 shows it again
        assert not d.find_element(By.ID, "notice").is_displayed(), d.find_element(By.ID, "notice").text
        assert d.execute_script("return localStorage.getItem('hoi.apiKey')") == key
        assert d.find_elements(By.CSS_SELECTOR, "#jobs-table tbody tr") == []  # the new tenant has no jobs yet
        _shot(d, shots, "9-key")
        assert _console_errors(d, allow=("status of 401",)) == []
        d.execute_script("localStorage.removeItem('hoi.apiKey')")
        d.get("about:blank")  # before its gateway goes: the jobs list polls


def test_hoi_view_serves_a_run_output(stack, browser, local_run, shots):
    """`hoi view` on a `hoi run` output, with the splat the service trained above copied in (a run's own
    --reconstruct trains for as long): the same result and 3D views, from the files alone."""
    out = local_run
    splat = None
    for job in httpx.get(f"{stack.gateway_url}/v1/jobs?limit=50").json()["jobs"]:
        arts = {a["name"]: a for a in httpx.get(f"{stack.gateway_url}/v1/jobs/{job['id']}/artifacts").json()["artifacts"]}
        if "object.splat" in arts:
            splat = httpx.get(arts["object.splat"]["url"]).content
            break
    if splat is None:
        pytest.skip("no job on this stack has a splat: run the module whole (test_submit_watch_result_and_3d trains one)")
    (out / "object.splat").write_bytes(splat)
    with hoi_view(out) as (url, base, _):
        d = _fresh(browser)
        d.get(url)
        _wait(d, lambda d: d.find_element(By.ID, "job-state").text == "succeeded", 20, "the run's state")
        rows = _check_result(d, shots, "10-view", 16)
        manifest = json.loads((out / "manifest.json").read_text())
        score = next(v for k, v in rows.items() if k.startswith("self-consistency"))
        assert score.startswith(f"{manifest['self_consistency']['warp_err']:.2f} over 15"), score
        d.find_element(By.ID, "tab-3d").click()
        _check_3d(d, shots, "11-view-3d")
        assert _console_errors(d) == []
        # submitting is the gateway's job: refused with a message saying so
        r = httpx.post(base + "/v1/jobs")
        assert r.status_code == 405 and "hoi stack up" in r.json()["detail"]


@pytest.fixture(scope="module")
def multi_job(stack, tmp_path_factory):
    """A succeeded job of two targets (a box and a person), each with its splat."""
    from hoi.synth.multi import synth_targets
    from services.client import Client

    seq = synth_targets(tmp_path_factory.mktemp("web-multi") / "pair", frames=8, seed=5, size=(96, 128))
    with Client(stack.gateway_url) as c:
        job = c.wait(c.submit(seq, chunk_size=4, reconstruction=RECON)["id"])
    assert job["state"] == "succeeded", job.get("error")
    return job


def test_a_multi_target_job_shows_each_target(stack, browser, shots, multi_job):
    """The object and the person of one job: the page lists both targets, shows the first's frames, and picking the
    other shows its own completed frames (another picture from the same input frame) and its own 3D splat."""
    d = _fresh(browser)
    d.get(f"{stack.gateway_url}/#/jobs/{multi_job['id']}")
    _wait(d, lambda d: d.find_element(By.ID, "frame-completed").get_attribute("data-frame") == "0", 60,
          "the first target's first frame")
    pick = Select(d.find_element(By.ID, "target"))
    assert d.find_element(By.ID, "target-pick").is_displayed()
    assert [o.get_attribute("value") for o in pick.options] == ["box", "person"]
    time.sleep(0.5)
    box = _readback(d, "#frame-completed")
    _shot(d, shots, "12-multi-box")
    pick.select_by_value("person")
    person = _changed_within(d, "#frame-completed", 0.02)
    assert person["changed"] > 0.02 * person["pixels"], (box, person)  # the person's completion, not the box's
    assert d.find_element(By.ID, "frame-completed").get_attribute("data-frame") == "0"
    _shot(d, shots, "13-multi-person")
    pick.select_by_value("box")
    d.find_element(By.ID, "tab-3d").click()
    _check_3d(d, shots, "14-multi-box-3d")
    assert _console_errors(d) == []


def _links(driver):
    """The download links by name, read in one script: the page replaces the table each time it re-lists, and
    elements found before that are stale after it."""
    return driver.execute_script("return Object.fromEntries([...document.querySelectorAll('#downloads a')]"
                                 ".map((a) => [a.textContent, a.href]))")


def _fetched(driver):
    return driver.execute_script("return performance.getEntriesByType('resource').map(e => e.name)")


def _artifact_listings(url) -> float:
    """How many artifact listings the gateway at `url` answered (its metrics)."""
    text = httpx.get(url + "/metrics", timeout=30).text
    key = 'hoi_http_requests_total{method="GET",route="/v1/jobs/{job_id}/artifacts",status="200"} '
    return sum(float(line[len(key):]) for line in text.splitlines() if line.startswith(key))


def test_a_page_left_open_gets_new_urls_before_its_presigned_ones_expire(stack, browser, shots, multi_job, tmp_path):
    """A gateway whose presigned URLs live 5 s: the page reads the listing again before they expire, and what it
    fetches after that (the other target's frames, the splat) comes from the new URLs. (moto's S3 does not refuse an
    expired URL, so the test checks which URLs are used; a real S3 or MinIO answers 403 to the old ones.)"""
    with _second_gateway(stack, {"HOI_PRESIGN_SECONDS": "5"}, tmp_path / "gateway-presign.log") as url:
        d = _fresh(browser)
        d.get(f"{url}/#/jobs/{multi_job['id']}")
        _wait(d, lambda d: d.find_element(By.ID, "frame-completed").get_attribute("data-frame") == "0", 60,
              "the first target's first frame")
        first = _links(d)
        assert "completed/person.tar" in first
        _wait(d, lambda d: all(_links(d)[n] != first[n] for n in first), 15, "the download links signed again")
        assert set(_links(d)) == set(first)
        # away on the jobs list, the job's links are not signed again; back on the job, they are at once (stale)
        d.get(f"{url}/#/jobs")
        time.sleep(1)  # a listing already asked for lands
        listed = _artifact_listings(url)
        time.sleep(9)  # two of the URLs' 4 s re-listings
        assert _artifact_listings(url) == listed
        signed = _links(d)
        d.get(f"{url}/#/jobs/{multi_job['id']}")
        _wait(d, lambda d: _artifact_listings(url) > listed, 10, "the listing read again")
        _wait(d, lambda d: _links(d)["manifest.json"] != signed["manifest.json"], 10, "the links signed again")
        Select(d.find_element(By.ID, "target")).select_by_value("person")
        person = first["completed/person.tar"].split("?")[0]
        _wait(d, lambda d: [u for u in _fetched(d) if u.startswith(person + "?")], 20, "the person's frames")
        assert [u for u in _fetched(d) if u.startswith(person + "?")] != [first["completed/person.tar"]]
        assert first["completed/person.tar"] not in _fetched(d)  # never the URL that had expired
        d.find_element(By.ID, "tab-3d").click()
        _wait(d, lambda d: d.find_element(By.ID, "splat-canvas").get_attribute("data-splats"), 60, "the splat")
        splat = next(first[n] for n in first if n.startswith("splat/person/") and n.endswith(".splat"))
        assert [u for u in _fetched(d) if u.startswith(splat.split("?")[0] + "?")]
        assert splat not in _fetched(d)
        # a timer held back (a laptop asleep): a download clicked once the links are stale is signed again first
        d.find_element(By.ID, "tab-result").click()
        # no timer from now on (one already running when it is cleared would schedule the next when it ends)
        d.execute_script("relistIn = () => {}; clearTimeout(current.relist)")
        time.sleep(1)  # a listing already asked for lands
        stale = _links(d)["manifest.json"]
        _wait(d, lambda d: d.execute_script("return Date.now() >= current.staleAt"), 10, "the links to go stale")
        page, tabs = d.current_window_handle, set(d.window_handles)
        d.find_element(By.LINK_TEXT, "manifest.json").click()
        _wait(d, lambda d: len(d.window_handles) > len(tabs), 10, "the download's tab")
        d.switch_to.window((set(d.window_handles) - tabs).pop())
        _wait(d, lambda d: d.current_url.startswith("http"), 10, "the download's URL")
        opened = d.current_url
        d.close()
        d.switch_to.window(page)
        assert opened.split("?")[0] == stale.split("?")[0] and opened != stale
        assert _console_errors(d, allow=("favicon.ico",)) == []  # the download's tab asked storage for one
        d.get("about:blank")  # before its gateway goes


def test_a_one_frame_run_shows_its_result_and_hides_what_it_has_none_of(browser, tmp_path):
    """One frame has no consecutive pair to score (its warp error is null): the result still loads. A run with no
    splat and one target shows no 3D tab and no target picker (CSS had overridden their hidden attribute)."""
    from hoi.amodal.pipeline import run_sequence
    from hoi.synth.scene import synth_sequence

    out = tmp_path / "out"
    run_sequence(synth_sequence(tmp_path / "one", frames=1, size=(96, 128)), out)
    with hoi_view(out) as (url, _, _):
        d = _fresh(browser)
        d.get(url)
        _wait(d, lambda d: d.find_elements(By.CSS_SELECTOR, "#figures tr"), 20, "the figures")
        score = d.find_element(By.CSS_SELECTOR, '#figures tr[data-figure="self-consistency"] td').text
        assert score == "no consecutive pairs to compare (one frame)", score
        _wait(d, lambda d: d.find_element(By.ID, "frames-loaded").text, 20, "the player")
        assert d.find_element(By.ID, "frames-loaded").text == "1 frame"
        assert not d.find_element(By.ID, "notice").is_displayed()
        assert not d.find_element(By.ID, "tab-3d").is_displayed()
        assert not d.find_element(By.ID, "target-pick").is_displayed()
        assert _console_errors(d) == []
    # as a fetched job's manifest: no input named, and the page says how to give one (another `hoi view`, so that
    # the browser's cache of the first one's input frames does not answer)
    fetched = tmp_path / "fetched"
    shutil.copytree(out, fetched)
    manifest = json.loads((fetched / "manifest.json").read_text())
    del manifest["input"]
    (fetched / "manifest.json").write_text(json.dumps(manifest))
    with hoi_view(fetched) as (url, _, _):
        d = _fresh(browser)
        d.get(url)
        _wait(d, lambda d: d.find_element(By.ID, "notice").is_displayed(), 20, "the input's notice")
        assert "--input" in d.find_element(By.ID, "notice").text
        assert _console_errors(d, allow=("input/frames/0",)) == []
