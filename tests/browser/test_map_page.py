"""The map page in a real browser: headless Chromium against ``rpr-serve`` on loopback.

One server for the module: first a small built index (real scans, stored clouds, verified
answers) for uploading scans, then, swapped in by an admin reload, a 100k-entry synthetic map
for drawing. Set ``RPR_UPDATE_SCREENSHOT=1`` to write ``docs/img/dashboard.png`` from the
demo's map (the slow test).
"""

from __future__ import annotations

import base64
import json
import os
import statistics
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.browser.conftest import Server
from tests.service.conftest import oxford_bytes, place_cloud, rotate_z, write_map
from tests.service.synthetic_map import synthetic_index

N_SMALL = 6
N_BIG = 100_000
KEY = "page-test-key"
REPO = Path(__file__).resolve().parents[2]
STATUSES = {"matched", "ambiguous", "unknown", "unverified"}


@pytest.fixture(scope="module")
def served(browser, tmp_path_factory):
    """(server, small index, 100k index); the browser is asked for first, so a missing one skips early.

    The server starts at once on a tiny synthetic map and loads its encoder while the two test
    maps are written here (on a 2-core machine, side by side); the tests then reload to theirs.
    """
    from index.build import build_index
    from model.encoder import Encoder, set_encoder_threads

    root = tmp_path_factory.mktemp("page")
    encoder = Encoder.from_pretrained(weights=None)
    server = Server(synthetic_index(root / "tiny", encoder, 12), root / "serve.log", admin_key=KEY)
    try:
        small = root / "small"
        # encode on a one-thread worker: beside the server and the other writes, a 2-thread
        # OpenMP team is many times slower on 2 cores (1.3 s against 3.5-16 s, measured)
        with ThreadPoolExecutor(1, initializer=set_encoder_threads, initargs=(1,)) as pool:
            built = pool.submit(build_index, write_map(root / "map", list(range(N_SMALL))), small,
                                encoder, progress=False)
            big = synthetic_index(root / "big", encoder, N_BIG, 4, 0)
            built.result()
        server.wait_ready()
        yield server, small, big
    finally:
        server.stop()


def use(server, index_dir):
    if server.current != index_dir:
        server.reload(index_dir)
        server.current = index_dir


def open_page(browser, url, height=860):
    page = browser.new_page(viewport={"width": 1400, "height": height})
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url + "/")  # redirects to /ui
    page.wait_for_selector("#map[data-state=ready]", timeout=60_000)
    return page, errors


def wait_answer(page, name):
    page.wait_for_function(
        "name => { const r = document.querySelector('#result');"
        " return r.dataset.file === name && ['done', 'error'].includes(r.dataset.state); }",
        arg=name, timeout=90_000)
    return page.get_attribute("#result", "data-state")


def pixel(page, x, y):
    return page.evaluate("([x, y]) => Array.from(document.getElementById('map').getContext('2d')"
                         ".getImageData(Math.round(x), Math.round(y), 1, 1).data)", [x, y])


def test_a_scan_uploaded_in_the_page_shows_its_answers_on_the_map(served, browser, tmp_path):
    server, small, _ = served
    use(server, small)
    page, errors = open_page(browser, server.url)
    assert page.url.endswith("/ui")
    assert page.get_attribute("#map", "data-entries") == str(N_SMALL)
    assert "map_run" in page.text_content("#legend") and f"{N_SMALL} entries" in page.text_content("#index-summary")

    # choose a file: a turned scan of place 4 as .npy, its format taken from the extension
    scan = tmp_path / "place4.npy"
    np.save(scan, rotate_z(place_cloud(4), 2.0))
    page.set_input_files("#scan-file", str(scan))
    assert wait_answer(page, "place4.npy") == "done", page.text_content("#result")
    answer = page.evaluate("window.rprDash.answer")
    assert answer["answer"]["submap_id"] == 4
    rows = page.locator("#matches tbody tr")
    assert rows.count() == 5 and rows.first.get_attribute("data-id") == "4"
    assert [rows.nth(i).get_attribute("data-id") for i in range(5)] == [str(m["id"]) for m in answer["matches"]]
    badge = page.text_content("#status-badge").strip()
    assert badge in STATUSES and badge == answer["answer"].get("status", "unverified")
    timings = page.text_content("#timings")
    assert "encode" in timings and f"total {answer['timings_ms']['total']:.1f} ms" in timings
    if answer["answer"].get("confidence") is not None:
        assert f"{answer['answer']['confidence'] * 100:.0f}%" in page.text_content("#result")
    # the best match is ringed on the map (white), where its entry is drawn
    page.evaluate("window.rprDash.drawNow()")
    sx, sy = page.evaluate("p => window.rprDash.toScreen(p.x, p.y)", answer["answer"]["position"])
    assert 0 < sx < 1400 - 360 and 0 < sy < 860
    assert min(pixel(page, sx + 13, sy)[:3]) > 200, "no ring around the best match"

    # drop a file: the same place turned otherwise, as oxford .bin, format chosen in the selector
    page.select_option("#scan-format", "oxford")
    data = base64.b64encode(oxford_bytes(rotate_z(place_cloud(2), -1.0))).decode()
    page.evaluate("""([b64, name]) => {
        const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
        const dt = new DataTransfer();
        dt.items.add(new File([bytes], name));
        document.getElementById('drop').dispatchEvent(new DragEvent('drop', {dataTransfer: dt, bubbles: true, cancelable: true}));
    }""", [data, "place2.bin"])
    assert wait_answer(page, "place2.bin") == "done", page.text_content("#result")
    assert page.locator("#matches tbody tr").first.get_attribute("data-id") == "2"

    # a file that is no scan: the service's error, shown with its code
    (tmp_path / "junk.npy").write_bytes(b"not a numpy file")
    page.select_option("#scan-format", "auto")
    page.set_input_files("#scan-file", str(tmp_path / "junk.npy"))
    assert wait_answer(page, "junk.npy") == "error"
    assert page.text_content("#result .badge") in ("scan_format", "empty_scan", "scan_value")

    # the live panel reads the service's metrics: three localisations in its window (at first,
    # the window is the time since the server started, long on a loaded machine: hence 2 digits)
    page.wait_for_function("document.getElementById('live-p50').textContent !== '–'", timeout=15_000)
    assert float(page.text_content("#live-p50")) > 0 and float(page.text_content("#live-rps")) > 0

    # pan and zoom
    before = page.evaluate("({...window.rprDash.view})")
    page.mouse.move(500, 400)
    page.mouse.wheel(0, -300)
    page.wait_for_function(f"window.rprDash.view.scale > {before['scale']} * 1.2")
    page.mouse.down()
    page.mouse.move(600, 400, steps=4)
    page.mouse.up()
    after = page.evaluate("({...window.rprDash.view})")
    assert after["cx"] < before["cx"]  # dragged right: the view moved left over the map

    # hover and click an entry: its fields and its stored points
    ex, ey = page.evaluate("""() => { const d = window.rprDash, m = d.map, i = 3;
        d.view.cx = m.x[i] + 30; d.view.cy = m.y[i]; d.drawNow();
        const [sx, sy] = d.toScreen(m.x[i], m.y[i]), r = document.getElementById('map').getBoundingClientRect();
        return [sx + r.left, sy + r.top]; }""")
    page.mouse.move(ex + 2, ey + 1)
    assert page.is_visible("#tooltip") and "entry 3" in page.text_content("#tooltip")
    page.mouse.click(ex + 2, ey + 1)
    page.wait_for_function("document.getElementById('entry-cloud').textContent.includes('stored points drawn')",
                           timeout=15_000)
    assert page.text_content("#entry-id") == "#3" and "map_run" in page.text_content("#entry-fields")
    page.screenshot(path=str(tmp_path / "dashboard.png"))
    assert errors == []
    page.close()


def test_a_100k_entry_map_loads_and_draws_fast(served, browser, tmp_path):
    server, _, big = served
    use(server, big)
    page, errors = open_page(browser, server.url)
    assert page.get_attribute("#map", "data-entries") == str(N_BIG)
    assert f"{N_BIG:,} of {N_BIG:,} entries" in page.text_content("#draw-info")
    # draw it again at 30 views (panning, then zooming in): each is one full redraw
    times = page.evaluate("""() => {
        const d = window.rprDash, out = [];
        for (let i = 0; i < 30; i++) {
            if (i < 15) d.view.cx += 20; else d.view.scale *= 1.15;
            d.drawNow(); out.push([d.stats.lastDrawMs, d.stats.pointsMs]);
        }
        return out;
    }""")
    draw_ms = statistics.median(t[0] for t in times)
    points_ms = statistics.median(t[1] for t in times[:15])
    load_ms = page.evaluate("window.rprDash.stats.loadMs")
    t0 = time.perf_counter()  # the listing alone, outside the browser: the server's share of the load
    listing = httpx.get(server.url + "/submaps", params={"format": "columns", "limit": N_BIG}, timeout=60)
    api_ms = (time.perf_counter() - t0) * 1e3
    assert listing.status_code == 200 and len(listing.json()["id"]) == N_BIG
    report = {"entries": N_BIG, "draw_ms_median": round(draw_ms, 2), "draw_ms_max": round(max(t[0] for t in times), 2),
              "points_layer_ms_median_full_view": round(points_ms, 2), "load_ms": round(load_ms, 1),
              "listing_api_ms": round(api_ms, 1), "listing_mb": round(len(listing.content) / 1e6, 2)}
    print("\n100k-entry map in headless Chromium:", json.dumps(report))
    (tmp_path / "draw.json").write_text(json.dumps(report))
    # loose bounds: a shared, loaded CI machine; measured figures are in the notes
    assert draw_ms < 250 and load_ms < 30_000
    # the nearest entry under the cursor is found through the grid, not a scan of 100k
    found = page.evaluate("""() => { const d = window.rprDash, m = d.map;
        const [sx, sy] = d.toScreen(m.x[54321], m.y[54321]);
        const ev = new PointerEvent('pointermove', {clientX: sx + document.getElementById('map').getBoundingClientRect().left,
                                                   clientY: sy + document.getElementById('map').getBoundingClientRect().top});
        document.getElementById('map').dispatchEvent(ev);
        return document.getElementById('tooltip').textContent; }""")
    assert "entry" in found
    page.screenshot(path=str(tmp_path / "map100k.png"))
    assert errors == []
    page.close()


@pytest.mark.slow
def test_the_demo_map_in_the_page(browser, tmp_path_factory):
    """The demo's map (the small simulated town), a raw scan of the run it leaves out; the screenshot."""
    from datasets.layout import read_scan_poses
    from service.demo import prepare_demo

    work = Path(os.environ.get("RPR_DEMO_DIR") or tmp_path_factory.mktemp("demo"))
    dataset, index_dir, query_run = prepare_demo(work)
    server = Server(index_dir, work / "serve-page.log")
    try:
        server.wait_ready()
        page, errors = open_page(browser, server.url, height=1000)
        scans = read_scan_poses(dataset / query_run)
        scan = scans[len(scans) // 3]
        page.set_input_files("#scan-file", str(scan.path))  # .bin: kitti from the extension
        assert wait_answer(page, Path(scan.path).name) == "done", page.text_content("#result")
        page.wait_for_function("document.getElementById('live-p50').textContent !== '–'", timeout=15_000)
        page.click("#matches tbody tr >> nth=0")  # the best entry, with its stored points
        page.wait_for_function("document.getElementById('entry-cloud').textContent.includes('stored points drawn')",
                               timeout=15_000)
        page.click("#zoom-fit")  # the whole town, the answers ringed on it
        page.mouse.move(1, 300)  # no tooltip in the picture
        page.wait_for_timeout(300)
        out = REPO / "docs" / "img" / "dashboard.png" if os.environ.get("RPR_UPDATE_SCREENSHOT") else \
            tmp_path_factory.mktemp("shot") / "dashboard.png"
        page.screenshot(path=str(out))
        assert errors == []
        page.close()
    finally:
        server.stop()
