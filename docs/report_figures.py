"""The README's picture of the report: its two main figures from a demo run, side by side.

    bayes-rmab demo --out /tmp/demo                        # NUTS by default
    python docs/report_figures.py /tmp/demo --out docs/report_example.png

The figures are the report's own (`bayes_rmab.workflow.report_html.forest_plot` of the reward
differences and `model_check_plot` of the predictive check), drawn from the demo's ``dataset.nc`` and
``posterior.nc`` with the check's seed and number of simulations the demo used.
"""

from __future__ import annotations

import argparse
import io
from pathlib import Path


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("demo", type=Path, help="a demo's output folder (dataset.nc, posterior.nc)")
    parser.add_argument("--out", type=Path, default=Path("docs/report_example.png"))
    parser.add_argument("--draws", type=int, default=200, help="predictive-check simulations (the demo's 200)")
    parser.add_argument("--seed", type=int, default=0, help="the demo's --seed")
    return parser.parse_args(argv)


def main(args: argparse.Namespace) -> Path:
    from PIL import Image

    import bayes_rmab as br
    from bayes_rmab.core.files import atomic_path
    from bayes_rmab.workflow.report import report_numbers
    from bayes_rmab.workflow.report_html import forest_plot, model_check_plot

    dataset = br.load_dataset(args.demo / "dataset.nc")
    result = br.load_fit(args.demo / "posterior.nc")
    ppc = br.posterior_predictive_check(result, dataset, num_draws=args.draws, seed=args.seed)
    numbers = report_numbers(result, dataset, ppc=ppc)
    images = []
    for figure in (forest_plot(numbers.differences), model_check_plot(numbers.check)):
        buffer = io.BytesIO()
        figure.savefig(buffer, format="png", dpi=110)
        images.append(Image.open(buffer).convert("RGB"))
    width, height = sum(image.width for image in images), max(image.height for image in images)
    picture = Image.new("RGB", (width, height), "white")
    left = 0
    for image in images:
        picture.paste(image, (left, 0))
        left += image.width
    with atomic_path(args.out, overwrite=True) as temporary:
        picture.quantize(256).save(temporary, format="PNG", optimize=True)
    print(f"wrote {args.out} ({width} x {height} px) from {result.method} on {args.demo}")
    return args.out


if __name__ == "__main__":
    main(parse_args())
