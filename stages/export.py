"""export@D: the headline pair's models in models/<D>/headline/, loadable by HeadlinePolicy.from_pretrained."""

from dmlram import layout
from dmlram.cli import stage_main, stage_setup
from dmlram.export import export_headline
from dmlram.windows import read_norm


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    d = args.dataset
    export_headline(layout.headline_dir(d), dataset=d, backbone=params.image.backbone,
                    regressor=params.state.regressor, norm=read_norm(layout.windows_dir(d)))


if __name__ == "__main__":
    main()
