"""`report.html` of a run and of the sensitivity study in headless Chromium: every image
loaded with a non-zero size, no console error, a screenshot that is not blank; the pages are
self-contained and hold every figure."""

import base64
import io
import os
import re
import shutil

import numpy as np
import pytest

from ensemble import cli

from .test_configs_planck import lookalike_data, scaled_run

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
DRIVER = shutil.which("chromedriver")
FIGURES = ("alpha", "alpha_correlation", "alpha_distribution", "trace", "D", "D_noise", "f_map", "spectra", "mask")
SENSITIVITY = ("sensitivity_D", "sensitivity_alpha", "sensitivity_maps", "sensitivity_spectra")


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    folder = tmp_path_factory.mktemp("html")
    data = lookalike_data(folder, ("smica",))
    with pytest.MonkeyPatch.context() as monkeypatch:
        monkeypatch.setenv("PLANCK_PR3", str(data))
        monkeypatch.setenv("PLANCK_FFP10", str(data))
        scaled_run("smica", folder, monkeypatch)
    return folder / "smica-results-report" / "common-mask-33" / "report.html"


@pytest.fixture(scope="module")
def sensitivity_page(tmp_path_factory):
    out = tmp_path_factory.mktemp("sensitivity")
    assert cli.main(["sensitivity", "--nside", "32", "--nsims", "20", "--thresholds", "11", "--gamma", "inf", "1",
                     "--out", str(out), "--quiet"]) == 0
    return out / "report.html"


@pytest.fixture(params=["run", "sensitivity"])
def pages(request):
    """``(page, the figures it must show)`` of a run and of the sensitivity study."""
    if request.param == "run":
        return request.getfixturevalue("page"), FIGURES
    return request.getfixturevalue("sensitivity_page"), SENSITIVITY


def test_pages_are_self_contained(pages):
    page, figures = pages
    text = page.read_text()
    assert not re.search(r"(src|href)=\"(?!data:)", text)  # nothing fetched
    assert sorted(re.findall(r'<img alt="([^"]+)"', text)) == sorted(figures)


def test_run_page_is_complete(page):
    text = page.read_text()
    for heading in ("Headline numbers", "Per threshold", "Configuration", "Provenance of the inputs"):
        assert f"<h2>{heading}</h2>" in text
    for label in ("α Fisher p", "α calibrated p", "γ (signal / noise)", "N sims", "D p against noise only"):
        assert f"<td class=k>{label}</td>" in text
    assert "COM_CMB_IQU-smica_0032_R3.00_full.fits" in text and "ffp10_directory" in text
    assert "noise_store: smica-noise.zarr" in text


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None or DRIVER is None,
                    reason="needs the Debian packages chromium and chromium-driver (apt-get install chromium "
                           "chromium-driver)")
def test_pages_render_in_headless_chromium(pages, tmp_path):
    page, figures = pages
    webdriver = pytest.importorskip("selenium.webdriver", reason="needs selenium (pip install selenium)")
    from PIL import Image

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                 "--window-size=1200,900"):
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    service = webdriver.ChromeService(executable_path=DRIVER, env={**os.environ, "TMPDIR": str(tmp_path)})
    driver = webdriver.Chrome(options=options, service=service)  # (its profile and sockets in tmp_path)
    try:
        driver.get(page.as_uri())
        images = driver.execute_script(
            "return Array.from(document.images).map(i => [i.alt, i.complete, i.naturalWidth, i.naturalHeight])")
        assert sorted(alt for alt, *_ in images) == sorted(figures)
        for alt, complete, width, height in images:
            assert complete and width > 0 and height > 0, alt
        errors = [entry for entry in driver.get_log("browser") if entry["level"] == "SEVERE"]
        assert errors == []
        shot = np.asarray(Image.open(io.BytesIO(base64.b64decode(driver.get_screenshot_as_base64()))).convert("L"))
        assert shot.std() > 10 and (shot < 128).mean() > 0.001
    finally:
        driver.quit()
