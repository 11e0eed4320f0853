"""Render the page `dvc plots show` writes in headless Chromium and check that it shows every
figure and every training curve, none broken.

    python tools/check_plots_page.py [--out dvc_plots] [--chromium /usr/bin/chromium]

Needs the pipeline's outputs (`make repro`), Debian's `chromium` (apt-get install chromium) and
npm: DVC's page loads vega from a CDN, which an offline machine cannot reach, so the page is
rendered with a template that loads vega, vega-lite and vega-embed from npm packages installed
under .cache/vega. A script in the template counts, once the page has settled, the vega charts
that drew something and the images that decoded; the check compares those counts with what
`dvc plots show --json` says the page holds. Writes <out>/index.html and <out>/screenshot.png.
"""

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VEGA = ROOT / ".cache" / "vega"
PACKAGES = {"vega": "vega@5", "vega-lite": "vega-lite@5", "vega-embed": "vega-embed@6"}
BUILDS = {"vega": "vega/build/vega.min.js", "vega-lite": "vega-lite/build/vega-lite.min.js",
          "vega-embed": "vega-embed/build/vega-embed.min.js"}

TEMPLATE = """<!DOCTYPE html>
<html>
<head>
  <meta charset="utf-8">
  <title>DML-RAM plots</title>
  {scripts_local}
  <style>table {{ border-spacing: 15px; }}</style>
</head>
<body>
  {{plot_divs}}
  <pre id="dmlram-check"></pre>
  <script>
    // once vega has drawn: how many charts drew marks, how many images decoded
    window.addEventListener("load", () => setTimeout(() => {{
      const charts = [...document.querySelectorAll(".vega-embed")];
      const drawn = charts.filter(c => c.querySelector("svg .mark-line, svg .mark-symbol, svg path, canvas")).length;
      const images = [...document.images];
      const broken = images.filter(i => !(i.complete && i.naturalWidth > 0)).map(i => i.getAttribute("src"));
      document.getElementById("dmlram-check").textContent =
        JSON.stringify({{charts: charts.length, drawn: drawn, images: images.length, broken: broken}});
    }}, 3000));
  </script>
</body>
</html>
"""


def fail(message: str) -> None:
    print(f"check-plots: {message}", file=sys.stderr)
    sys.exit(1)


def vega_scripts() -> str:
    missing = [name for name, build in BUILDS.items() if not (VEGA / "node_modules" / build).is_file()]
    if missing:
        if not shutil.which("npm"):
            fail("npm is needed to install vega for an offline page (apt-get install npm)")
        subprocess.run(["npm", "install", "--silent", "--no-save", "--prefix", str(VEGA), *PACKAGES.values()],
                       check=True)
    return "\n  ".join(f'<script src="{(VEGA / "node_modules" / b).as_uri()}"></script>' for b in BUILDS.values())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--project", type=Path, default=ROOT, help="the DVC project (default: this one)")
    parser.add_argument("--out", type=Path, default=None, help="default: <project>/dvc_plots")
    parser.add_argument("--chromium", default=shutil.which("chromium") or "/usr/bin/chromium")
    args = parser.parse_args()
    args.out = (args.out or args.project / "dvc_plots").resolve()
    if not Path(args.chromium).is_file():
        fail(f"{args.chromium}: not found; install Debian's chromium (apt-get install chromium) or pass --chromium")
    shown = json.loads(subprocess.run(["dvc", "plots", "show", "--json"], cwd=args.project, capture_output=True,
                                      text=True, check=True).stdout)["data"]
    expected_charts = sum(1 for entries in shown.values() if entries[0]["type"] == "vega")
    expected_images = sum(1 for entries in shown.values() if entries[0]["type"] == "image")
    curves = [k for k in shown if k.startswith("dvclive/")]
    if not curves:
        fail("dvc plots show has no training curves: run `make repro` first")
    with tempfile.NamedTemporaryFile("w", suffix=".html", delete=False) as tmpl:
        tmpl.write(TEMPLATE.format(scripts_local=vega_scripts()))
    shown_run = subprocess.run(["dvc", "plots", "show", "--html-template", tmpl.name, "-o", str(args.out)],
                               cwd=args.project, capture_output=True, text=True, check=True)
    if "WARNING" in shown_run.stdout + shown_run.stderr:
        fail(f"dvc plots show warned: {shown_run.stdout + shown_run.stderr}")
    page = (args.out / "index.html").as_uri()
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             "--allow-file-access-from-files", "--virtual-time-budget=15000",
             f"--user-data-dir={tempfile.mkdtemp(prefix='chromium-')}"]
    dom = subprocess.run([args.chromium, *flags, "--dump-dom", page], capture_output=True, text=True, timeout=180).stdout
    subprocess.run([args.chromium, *flags, "--window-size=1400,6000", f"--screenshot={args.out / 'screenshot.png'}", page],
                   capture_output=True, timeout=180)
    found = re.search(r'<pre id="dmlram-check">(.*?)</pre>', dom, re.S)
    if not found or not found.group(1).strip():
        fail("the page's check script did not run (vega failed to load?)")
    got = json.loads(found.group(1).replace("&quot;", '"'))
    print(f"check-plots: {got['drawn']}/{expected_charts} vega charts drawn ({len(curves)} training curves), "
          f"{got['images'] - len(got['broken'])}/{expected_images} figures decoded; screenshot {args.out / 'screenshot.png'}")
    if got["charts"] != expected_charts or got["drawn"] != expected_charts:
        fail(f"expected {expected_charts} drawn charts, the page has {got['charts']} of which {got['drawn']} drew")
    if got["images"] != expected_images or got["broken"]:
        fail(f"expected {expected_images} figures, the page has {got['images']}, broken: {got['broken']}")


if __name__ == "__main__":
    main()
