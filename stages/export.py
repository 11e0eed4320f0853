"""export@D: the headline pair's models in models/<D>/headline/, loadable by HeadlinePolicy.from_pretrained."""

from dmlram.core import layout
from dmlram.core.cli import stage_main, stage_setup
from dmlram.data.windows import read_norm
from dmlram.deploy.export import export_headline


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    d = args.dataset
    export_headline(layout.headline_dir(d), dataset=d, backbone=params.image.backbone,
                    regressor=params.state.regressor, norm=read_norm(layout.windows_dir(d)))


if __name__ == "__main__":
    main()
