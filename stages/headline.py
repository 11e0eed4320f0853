"""headline: the headline pair (image.backbone + state.regressor) checked against what is compared
(image.compare, state.compare) and recorded in data/headline.json.

Every stage that reads the headline's files depends on this one, so DVC runs it first: a headline
outside the compared models gets this project's one-line error naming the list and how to add
it, before DVC would look for files that no stage makes."""

from dmlram.core import layout
from dmlram.core.atomic import write_json
from dmlram.core.cli import stage_main, stage_setup


@stage_main
def main() -> None:
    _, params = stage_setup(__doc__)  # validating params.yaml is the check
    b, r = params.image.backbone, params.state.regressor
    write_json(layout.HEADLINE, {"backbone": b, "regressor": r, "pair": layout.pair(b, r)})


if __name__ == "__main__":
    main()
