"""Drives depthkit serve's page in headless Chromium (Playwright, the Debian chromium binary).

    page_check.py URL IMAGE OUT_DIR X Y [--key KEY]

Loads the page, enters the key when given, uploads a file that is not an image (the error
shown), then IMAGE, waits for the result, hovers over the
depth panel at image pixel (X, Y), downloads the .npy and the 16-bit PNG, switches to 3-D, and
saves into OUT_DIR: page.png (the whole page), depth.png (the depth panel as shown),
depth_canvas.png (the depth canvas at its own resolution), page_3d.png, viewer.png (the 3-D
view), download.npy, download_16bit.png. Prints one JSON object with what the page showed.
Exits non-zero (with the reason) on any failure, a console error or an uncaught page error
included. The Rust test (tests/serve_page.rs) checks the numbers.
"""

import argparse
import base64
import json
import os
import sys
import tempfile
import time

from playwright.sync_api import sync_playwright

FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    # WebGL on the CPU (SwiftShader): headless with --disable-gpu has no other WebGL.
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("url")
    ap.add_argument("image")
    ap.add_argument("out")
    ap.add_argument("x", type=int)
    ap.add_argument("y", type=int)
    ap.add_argument("--key")
    ap.add_argument("--chromium", default=os.environ.get("SERVE_PAGE_CHROMIUM", "/usr/bin/chromium"))
    a = ap.parse_args()
    problems = []
    result = {}
    start = time.monotonic()
    marks = result["seconds"] = {}

    def mark(name):
        marks[name] = round(time.monotonic() - start, 2)
    with tempfile.TemporaryDirectory() as profile, sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            profile,
            executable_path=a.chromium,
            headless=True,
            args=FLAGS,
            viewport={"width": 1360, "height": 860},
            device_scale_factor=1,
            accept_downloads=True,
        )
        ctx.set_default_timeout(20_000)
        page = ctx.pages[0] if ctx.pages else ctx.new_page()
        phase = {"key_entered": not a.key, "bad_upload": False}

        def console(m):
            # Before the key is entered the page's first call is refused, as it should be, and so
            # is the upload of a file that is not an image.
            expected = (not phase["key_entered"] and "status of 401" in m.text) or (
                phase["bad_upload"] and "status of 400" in m.text
            )
            if m.type == "error" and not expected:
                problems.append(f"console: {m.text}")

        page.on("console", console)
        page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
        mark("chromium")
        page.goto(a.url)
        if a.key:
            page.wait_for_selector("#key-panel:not([hidden])")
            page.fill("#key-input", a.key)
            phase["key_entered"] = True
            page.click("#key-form button[type=submit]")
        page.wait_for_selector("body[data-state=idle]")
        result["model_line"] = page.inner_text("#model-text")
        page.screenshot(path=os.path.join(a.out, "page_empty.png"))

        mark("page")
        # A file that is not an image: the server's JSON error is shown, and the page recovers.
        bad = os.path.join(a.out, "not-an-image.png")
        with open(bad, "wb") as f:
            f.write(b"this is not an image")
        phase["bad_upload"] = True
        page.set_input_files("#file", bad)
        page.wait_for_selector("body[data-state=error]")
        phase["bad_upload"] = False
        result["error"] = {"text": page.inner_text("#error"), "code": page.get_attribute("#error", "data-code")}
        os.remove(bad)
        page.set_input_files("#file", a.image)
        page.wait_for_selector("body[data-state=done], body[data-state=error]")
        mark("depth")
        if page.get_attribute("body", "data-state") == "error":
            raise SystemExit("the page shows an error: " + page.inner_text("#error"))
        canvas = page.locator("#depth-canvas")
        w = int(canvas.get_attribute("width"))
        h = int(canvas.get_attribute("height"))
        box = canvas.bounding_box()
        # The centre of pixel (x, y) on the screen.
        page.mouse.move(box["x"] + (a.x + 0.5) * box["width"] / w, box["y"] + (a.y + 0.5) * box["height"] / h)
        readout = page.locator("#readout")
        page.wait_for_function("document.getElementById('readout').dataset.value !== ''")
        result.update(
            width=w,
            height=h,
            x=int(readout.get_attribute("data-x")),
            y=int(readout.get_attribute("data-y")),
            value=readout.get_attribute("data-value"),
            readout=readout.inner_text(),
            meta=page.inner_text("#meta"),
            colorbar=[page.inner_text("#bar-lo"), page.inner_text("#bar-hi")],
        )
        page.screenshot(path=os.path.join(a.out, "page.png"))
        page.locator("#depth-frame").screenshot(path=os.path.join(a.out, "depth.png"))
        url = page.evaluate("document.getElementById('depth-canvas').toDataURL('image/png')")
        with open(os.path.join(a.out, "depth_canvas.png"), "wb") as f:
            f.write(base64.b64decode(url.split(",", 1)[1]))

        for button, name in [("#dl-npy", "download.npy"), ("#dl-png16", "download_16bit.png")]:
            with page.expect_download() as d:
                page.click(button)
            d.value.save_as(os.path.join(a.out, name))
            result.setdefault("download_names", []).append(d.value.suggested_filename)

        mark("2d")
        page.click("#view-3d")
        page.wait_for_selector("#viewer[data-ready='1'], #viewer[data-error]")
        mark("3d_ready")
        err = page.get_attribute("#viewer", "data-error")
        if err:
            raise SystemExit("the 3-D view failed: " + err)
        page.screenshot(path=os.path.join(a.out, "page_3d.png"))
        # Orbit a little, as a user would: the view draws new frames.
        frames = int(page.get_attribute("#viewer", "data-frames"))
        vb = page.locator("#viewer-canvas").bounding_box()
        cx, cy = vb["x"] + vb["width"] / 2, vb["y"] + vb["height"] / 2
        page.mouse.move(cx, cy)
        page.mouse.down()
        page.mouse.move(cx + 60, cy + 20, steps=2)
        page.mouse.up()
        page.wait_for_function(f"Number(document.getElementById('viewer').dataset.frames) > {frames}")
        result["vertices"] = int(page.get_attribute("#viewer", "data-vertices"))
        page.locator("#viewer").screenshot(path=os.path.join(a.out, "viewer.png"))
        mark("3d")
        ctx.close()
    result["problems"] = problems
    print(json.dumps(result))
    if problems:
        sys.exit("problems in the page:\n" + "\n".join(problems))


if __name__ == "__main__":
    main()
