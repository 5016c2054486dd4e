"""The operator screen in real headless Chromium (Debian `chromium` + `chromium-driver`,
installed by scripts/setup.sh): it follows `cell start` from another terminal live, its
Pause button pauses the cell, its E-STOP button stops the arm twin."""

from __future__ import annotations

import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

from hal.base import ArmState
from tests.conftest import REPO
from tests.test_control_plane import running_cell

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"


@pytest.fixture
def browser():
    missing = [p for p in (CHROMIUM, CHROMEDRIVER) if shutil.which(p) is None]
    if missing:  # a failure, not a skip: CI must install them
        pytest.fail(f"headless Chromium is needed for the HMI test; missing {', '.join(missing)} "
                    f"(apt-get install chromium chromium-driver, as scripts/setup.sh does)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
                "--window-size=1280,1000"):
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    driver.set_page_load_timeout(30)
    try:
        yield driver
    finally:
        driver.quit()


def test_the_operator_screen_follows_and_commands_the_cell(tmp_path, browser):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    def shown_state() -> str:
        return browser.find_element(By.ID, "state").get_attribute("data-state")

    def wait(cond, timeout_s: float = 60.0):
        return WebDriverWait(browser, timeout_s, poll_frequency=0.02).until(lambda _: cond())

    def still(arm) -> bool:
        q0 = arm.get_joint_positions()
        time.sleep(0.5)
        return np.array_equal(arm.get_joint_positions(), q0)

    with running_cell(tmp_path) as cell:
        arm = cell.devices.arm
        browser.get(f"http://{cell.address}/")
        wait(lambda: shown_state() == "idle")
        wait(lambda: browser.find_element(By.ID, "link").text == "live")
        assert browser.find_element(By.ID, "cycle").text == "0"
        # the diagram has every state, the current one highlighted
        nodes = browser.find_elements(By.CSS_SELECTOR, "#diagram g.state")
        assert len(nodes) == 14
        assert browser.find_element(By.ID, "node-idle").get_attribute("class") == "state current"

        proc = subprocess.run([sys.executable, "-m", "cell.cli", "start", "--connect", cell.address],
                              capture_output=True, text=True, cwd=REPO, timeout=60)
        assert proc.returncode == 0, proc.stderr
        wait(lambda: shown_state() not in ("idle", ""))  # pushed, no reload
        wait(lambda: browser.find_element(By.ID, "cycle").text == "1")

        cell.wait_for(cell.arm_moving)
        browser.find_element(By.ID, "btn-pause").click()
        wait(lambda: shown_state() == "paused")
        assert cell.controller.state.value == "paused"
        assert "current" in browser.find_element(By.ID, "node-paused").get_attribute("class")
        assert still(arm), "the arm twin moved while paused"

        browser.find_element(By.ID, "btn-resume").click()
        wait(lambda: shown_state() != "paused")
        # the first finished cycle's picture appears
        wait(lambda: browser.execute_script(
            "const i = document.getElementById('picture'); return !i.hidden && i.naturalWidth > 0;"))
        assert browser.find_element(By.ID, "picked").text in ("1", "2")

        cell.wait_for(cell.arm_moving)
        browser.find_element(By.ID, "btn-estop").click()
        cell.wait_for(lambda: arm.get_status().state is ArmState.ESTOP
                      and not np.any(arm.get_status().joint_velocity_rad_s), timeout_s=2.0)
        wait(lambda: shown_state() == "estopped")
        assert still(arm), "the arm twin moved after the e-stop"
        browser.find_element(By.ID, "btn-start").click()  # refused: the screen says why
        wait(lambda: "start refused in state estopped" in browser.find_element(By.ID, "message").text)
        assert still(arm) and cell.controller.state.value == "estopped"
