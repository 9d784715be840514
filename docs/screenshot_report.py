"""Screenshots of a bayes-rmab report in a real headless browser, at desktop and phone widths.

    bayes-rmab demo --quick --out /tmp/demo
    python docs/screenshot_report.py /tmp/demo/report.html --out docs     # docs/report_1280.png, docs/report_420.png

Each width is a fresh page in headless Chromium, driven by Playwright: 1280 px as a desktop
window, widths under 800 px as a phone (a mobile viewport that honours the page's viewport tag,
touch).  The folded sections are opened, and the page is laid out, measured and photographed
whole.  What is measured, and printed:
whether anything is wider than the screen (the page must not scroll sideways: tables scroll inside
their own box and figures shrink), which tables scroll, and how large the figures' text ends up
(the report draws it at 9 to 12 pt at 150 dpi).  The exit code is 1 when something is too wide.

Needs the Python package ``playwright`` (``pip install playwright``; its own browser download is not
needed) and a Chromium: Debian's package ``chromium`` (``apt-get install chromium``), any Chrome or
Chromium given with ``--browser``, or Playwright's own (``playwright install chromium``, where its
download is reachable).  Chromium is started with the flags that work on a closed network.  The
screenshots are reduced to 256 colours with Pillow (installed with matplotlib) unless ``--full-colour``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable", "chrome")
# no calls home: on a closed network they fail, many at a time
FLAGS = ("--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
         "--disable-quic")
PHONE_BELOW = 800  # CSS pixels: narrower windows are emulated as a phone
FIGURE_DPI = 150  # the report's figures (bayes_rmab.workflow.report._png)
SMALLEST_POINTS = 9  # the smallest text in the report's figures

# Run in the page: how wide it lays out, what sticks out of the window, which tables scroll, and
# the figures' displayed and natural widths.  Elements inside a sideways-scrolling box are that
# box's business, so only the box itself is checked.
_MEASURE = """() => {
  const root = document.documentElement, limit = root.clientWidth + 1, wide = [];
  for (const el of document.body.querySelectorAll('*')) {
    const box = el.closest('.scroll');
    if (box && box !== el) continue;
    const right = el.getBoundingClientRect().right;
    if (right > limit) wide.push(`${el.tagName.toLowerCase()}${el.className ? '.' + el.className : ''} to ${Math.round(right)} px`);
  }
  const scrolling = [...document.querySelectorAll('.scroll')].filter(b => b.scrollWidth > b.clientWidth + 1).length;
  const figures = [...document.querySelectorAll('img')].map(i => [i.getBoundingClientRect().width, i.naturalWidth]);
  return {width: root.scrollWidth, height: root.scrollHeight, viewport: root.clientWidth, too_wide: wide,
          tables: document.querySelectorAll('table').length, scrolling, figures};
}"""


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("report", type=Path, help="the report's HTML file")
    parser.add_argument("--out", type=Path, default=Path("docs"), help="folder for report_<width>.png")
    parser.add_argument("--widths", type=int, nargs="+", default=[1280, 420], help="window widths in CSS pixels")
    parser.add_argument("--height", type=int, default=900, help="window height in CSS pixels (the shot is whole)")
    parser.add_argument("--scale", type=float, default=1.0, help="device pixel ratio of the screenshots")
    parser.add_argument("--browser", help="Chromium or Chrome executable (default: the first on PATH, else "
                                          "Playwright's own)")
    parser.add_argument("--closed", action="store_true",
                        help="leave the folded sections (per beneficiary, call list, provenance) folded; by default "
                             "they are opened, so their tables are measured and shown")
    parser.add_argument("--full-colour", dest="palette", action="store_false",
                        help="keep the browser's full-colour PNG (by default it is reduced to 256 colours with Pillow)")
    parser.add_argument("--measure-only", action="store_true", help="print the measurements, take no screenshot")
    return parser.parse_args(argv)


def find_browser(name: str | None = None) -> str | None:
    """The browser executable: ``name`` (a path or a command), else the first of `BROWSERS` on PATH."""
    if name:
        found = shutil.which(name) or (name if Path(name).exists() else None)
        if found is None:
            raise SystemExit(f"--browser {name!r}: no such executable")
        return found
    return next((path for path in map(shutil.which, BROWSERS) if path), None)


def _to_palette(path: Path) -> None:
    """Rewrite a PNG with 256 colours and no dithering: about a third of the size, text as sharp."""
    from PIL import Image

    with Image.open(path) as image:
        palette = image.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    palette.save(path, optimize=True)


def text_size(figure: list[float], points: float = SMALLEST_POINTS) -> float:
    """CSS pixels of ``points``-point text in a figure shown ``figure[0]`` px wide, ``figure[1]`` px natural."""
    shown, natural = figure
    return points / 72 * FIGURE_DPI * shown / natural if natural else float("nan")


def main(args: argparse.Namespace) -> dict:
    """Measure (and photograph) the report at each width; -> {width: measurements (+ "png")}."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        raise SystemExit("needs the Python package playwright: pip install playwright") from None
    if not args.report.is_file():
        raise SystemExit(f"{str(args.report)!r} is not a file")
    executable = find_browser(args.browser)
    results = {}
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=executable, args=list(FLAGS))
        try:
            for width in args.widths:
                phone = width < PHONE_BELOW
                page = browser.new_page(viewport={"width": width, "height": args.height}, is_mobile=phone,
                                        has_touch=phone, device_scale_factor=args.scale)
                page.goto(args.report.resolve().as_uri(), wait_until="load")
                if not args.closed:  # folded tables are laid out only when open
                    page.evaluate("() => document.querySelectorAll('details').forEach(d => { d.open = true; })")
                found = page.evaluate(_MEASURE)
                if not args.measure_only:
                    args.out.mkdir(parents=True, exist_ok=True)
                    path = args.out / f"report_{width}.png"
                    page.screenshot(path=str(path), full_page=True)
                    if args.palette:
                        _to_palette(path)
                    found["png"] = str(path)
                page.close()
                # a phone lays the page out at its own width only when the page has a viewport tag
                found["fits"] = (found["width"] <= found["viewport"] and not found["too_wide"]
                                 and found["viewport"] == width)
                results[width] = found
                smallest = min((text_size(f) for f in found["figures"]), default=float("nan"))
                print(
                    f"{width:>5} px ({'phone' if phone else 'desktop'}): page {found['width']} x {found['height']} px "
                    f"in a {found['viewport']} px window; "
                    + ("nothing wider than the window" if found["fits"] else f"TOO WIDE: {found['too_wide'][:5] or 'the page'}")
                    + f"; {found['scrolling']} of {found['tables']} tables scroll sideways in their box; "
                    f"smallest figure text about {smallest:.1f} px"
                    + (f"; screenshot {found['png']}" if "png" in found else "")
                )
        finally:
            browser.close()
    return results


if __name__ == "__main__":
    outcome = main(parse_args())
    sys.exit(0 if all(found["fits"] for found in outcome.values()) else 1)
