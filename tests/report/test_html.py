"""The experiment page (``report.html``) of a small real sweep, loaded in a real browser (the system
chromium, driven headless by Playwright): no console errors, every image loaded, the hover/click flip
shows the reference, the exposure slider swaps the PNGs, the screenshot is not blank. Plus the page's
building blocks (tone map, crops, error maps) on hand-made images."""
from __future__ import annotations

import contextlib
import os

import numpy as np
import pytest

from harness.experiment import sweep
from harness.render import backend
from harness.experiment import config
from harness.report import page
from harness.report.write import write_report

from helpers.configs import CONFIG  # noqa: E402 - the same tiny real sweep (cornell-box 16x16, pt and ppg, 2 runs)

SWEEP = CONFIG.replace("name: c", "name: page").replace("{reference_spp: 64}", "{reference_spp: 64, checkpoints_spp: [8, 16]}")


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    root = tmp_path_factory.mktemp("results")
    cfg = root / "c.yaml"
    cfg.write_text(SWEEP)
    out = sweep.run_experiment(config.load(str(cfg)), str(root / "page"), quiet=True)
    paths = write_report(out)
    return out, paths


def test_the_page_and_its_assets_are_written(swept):
    out, paths = swept
    assert paths["html"] == os.path.join(out, "report.html")
    text = open(paths["html"]).read()
    for needle in ("cornell-box", "pt", "ppg", "HDR-FLIP", "paired ratio vs pt", "variant", "exposure"):
        assert needle in text, needle
    assert "http://" not in text and "https://" not in text  # opens offline: nothing from the network
    shots = os.listdir(os.path.join(out, "report", "cornell-box"))
    for name in ("reference", "pt", "ppg"):
        assert all(f"{name}_e{s}.png" in shots for s in page.EXPOSURE_STOPS), name
    assert {"pt_relmse.png", "pt_flip.png", "relmse_bar.png", "flip_bar.png", "time_memory.png"} <= set(shots)
    # the index of the results folder links the page
    assert "page/report.html" in open(os.path.join(os.path.dirname(out), "index.html")).read()
    # FLIP reached the runs and the Markdown table
    import pandas as pd
    runs = pd.read_csv(os.path.join(out, "runs.csv"))
    assert runs.flip.between(0, 1).all() and "## HDR-FLIP" in open(paths["table_md"]).read()
    assert runs.peak_rss_render_mb.notna().all() and runs[runs.method == "ppg"].peak_rss_training_mb.notna().all()


@contextlib.contextmanager
def browser_tab():
    """(browser, tab, errors): a headless chromium tab collecting console errors, page errors and
    failed requests."""
    chromium = backend.find_chromium()
    if chromium is None:
        pytest.fail(f"no chromium: {backend.CHROMIUM_HINT}")
    from playwright.sync_api import sync_playwright
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=["--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu"])
        tab = browser.new_page(viewport={"width": 1200, "height": 900})
        errors = []
        tab.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        tab.on("pageerror", lambda e: errors.append(str(e)))
        tab.on("requestfailed", lambda r: errors.append(f"failed: {r.url}"))
        yield browser, tab, errors


def test_page_in_a_real_browser(swept, tmp_path):
    out, paths = swept
    from PIL import Image
    with browser_tab() as (browser, tab, errors):
        tab.goto("file://" + paths["html"], wait_until="load")
        assert errors == []
        sizes = tab.evaluate("Array.from(document.images).map(i => [i.alt, i.complete, i.naturalWidth])")
        assert len(sizes) >= 10 and all(done and w > 0 for _, done, w in sizes), sizes
        shot = tab.locator("img.shot[alt='ppg']")
        assert shot.get_attribute("src").endswith("/ppg_e0.png")
        shot.hover()
        assert shot.get_attribute("src").endswith("/reference_e0.png")  # hover shows the reference
        tab.mouse.move(0, 0)
        assert shot.get_attribute("src").endswith("/ppg_e0.png")
        shot.click()  # pinned: stays on the reference after the pointer leaves
        tab.mouse.move(0, 0)
        assert shot.get_attribute("src").endswith("/reference_e0.png")
        shot.click()
        tab.mouse.move(0, 0)
        tab.evaluate("s => { s.value = '1'; s.dispatchEvent(new Event('input')); }",
                     tab.locator("#exposure").element_handle())
        assert shot.get_attribute("src").endswith("/ppg_e1.png")
        tab.wait_for_function("Array.from(document.images).every(i => i.complete && i.naturalWidth > 0)")
        png = tmp_path / "shot.png"
        tab.screenshot(path=str(png), full_page=True)
        assert errors == []
        browser.close()
    pixels = np.asarray(Image.open(png).convert("L"), dtype=np.float32)
    assert pixels.shape[0] > 500 and pixels.std() > 10  # not a blank page


def test_probe_switch_in_a_real_browser(swept):
    """The learned-distribution view: a marker per probe on the image; clicking one shows that probe's
    maps (reference, every method's mixture, the guides of the methods that guide) and hides the rest."""
    out, paths = swept
    with browser_tab() as (browser, tab, errors):
        tab.goto("file://" + paths["html"], wait_until="load")
        markers = tab.locator("button.probe")
        n = markers.count()
        assert n >= 2, n

        def visible():
            return tab.evaluate("Array.from(document.querySelectorAll('.probe-maps')).filter(p => !p.hidden)"
                                ".map(p => p.dataset.probe)")
        assert visible() == ["0"]
        first = tab.locator(".probe-maps[data-probe='0'] img.probe-map")
        alts = [first.nth(k).get_attribute("alt") for k in range(first.count())]
        assert alts == ["probe 1 reference", "probe 1 pt_mixture", "probe 1 ppg_guide", "probe 1 ppg_mixture"], alts
        markers.nth(n - 1).click()
        assert visible() == [str(n - 1)]
        assert tab.locator("button.probe.active").get_attribute("data-probe") == str(n - 1)
        shown = tab.locator(f".probe-maps[data-probe='{n - 1}'] img.probe-map")
        assert shown.count() == 4 and all(shown.nth(k).is_visible() for k in range(4))
        assert not first.nth(0).is_visible()
        markers.nth(0).click()
        assert visible() == ["0"]
        sizes = tab.evaluate("Array.from(document.querySelectorAll('img.probe-map')).map(i => [i.complete, i.naturalWidth])")
        assert all(done and w == 128 for done, w in sizes), sizes      # every map's PNG loads: 128 azimuth cells
        assert errors == []
        browser.close()


def test_tonemap_is_srgb_and_exposure_doubles_linear_light():
    x = np.full((1, 1, 3), 0.25, np.float32)
    import colour
    assert page.tonemap(x, 1.0)[0, 0, 0] == round(float(colour.cctf_encoding(0.25, function="sRGB")) * 255)
    assert page.tonemap(x, 2.0)[0, 0, 0] == round(float(colour.cctf_encoding(0.5, function="sRGB")) * 255)
    assert page.tonemap(np.full((1, 1, 3), np.nan, np.float32), 1.0)[0, 0, 0] == 0


def test_crops_go_where_the_images_differ_and_do_not_overlap():
    a = np.zeros((64, 96, 3), np.float32)
    b = a.copy()
    b[40:50, 70:80] = 1.0   # the big difference
    b[5:9, 5:9] = 1.0       # a smaller one
    crops = page.choose_crops([a, b], 16, n=3)
    (x0, y0), (x1, y1) = crops[:2]
    assert x0 <= 70 and x0 + 16 >= 80 and y0 <= 40 and y0 + 16 >= 50
    assert x1 <= 5 and x1 + 16 >= 9 and y1 <= 5 and y1 + 16 >= 9
    assert abs(x0 - x1) >= 16 or abs(y0 - y1) >= 16
    assert page.choose_crops([a, a], 16) == []  # identical images: nothing to show


def test_relmse_map_matches_the_metric_definition():
    r = np.full((2, 2, 3), 0.5, np.float32)
    y = r.copy()
    y[0, 0] = [1.0, 0.5, 0.5]
    y[1, 1, 0] = np.nan
    e = page.relmse_map(y, r)
    assert e[0, 0] == pytest.approx(0.25 / (0.25 + 0.01) / 3)
    assert e[0, 1] == 0 and np.isinf(e[1, 1])
