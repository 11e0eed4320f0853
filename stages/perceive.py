"""perceive@D: perceive, then act (dmlram.models.perception): `perception.layouts` initial layouts
of D's scene rendered from the camera `perception.camera` names for it (dmlram.sources.layouts;
each with each object named where there are two), their first frames' frozen `spatial.backbone`
maps, and a FiLM head fitted to say where the named object and the place target are (the
simulator's labels: sim only). Writes the head (perception.safetensors, with its maps, camera and
text encoder in its info) and its report (perception.json), or only a line saying why there is
none (perception.layouts 0, recorded data). rollout_baselines@D rolls the privileged control
out acting on its estimates (`perceived`) beside its blind control and the instruction swap."""

import time

import torch

from dmlram.core import layout, timing
from dmlram.core.atomic import atomic_path, write_json
from dmlram.core.cli import stage_main, stage_setup
from dmlram.data.language import Instructions, not_run_reason
from dmlram.features.maps import MapEmbedder
from dmlram.models.perception import fit_perception, perception_camera
from dmlram.models.privileged import TASK_NAMES
from dmlram.sources.layouts import LAYOUT_OFFSET, render_layouts


def why_not(cfg, params) -> str | None:
    if params.perception.layouts == 0:
        return "perception.layouts is 0; `dvc exp run -S perception.layouts=1000` teaches it on 1000 layouts"
    if cfg.source != "sim":
        return f"recorded ({cfg.source}) data: no scene to render layouts in, no labels of where the objects are"
    return None


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    d, hp, b = args.dataset, params.perception, params.spatial.backbone
    cfg = params.dataset(d)
    torch.set_num_threads(1)  # as in the workers: the maps and the fit on one thread, so the files do not depend on the cores
    with atomic_path(layout.perception_dir(d), is_dir=True) as out:
        reason = why_not(cfg, params)
        if reason:
            layout.write_not_run(out, reason)
            return
        camera = perception_camera(cfg, hp)
        embedder = MapEmbedder(b, params.image.weights_for(b), (cfg.image_size, cfg.image_size), params.seed)
        start = time.perf_counter()
        # each worker's frames embedded where they were rendered
        rendered = render_layouts(cfg.model_copy(update={"camera": camera}), hp.layouts, embed=embedder.maps)
        maps = rendered["frames"]
        seconds = {"render_and_maps": round(time.perf_counter() - start, 1)}
        # where the instructions vary (embed_language's table holds every one the scene can give), FiLM reads them
        text = Instructions(layout.language_dir(d), params.language.encoder) if not_run_reason(layout.language_dir(d)) is None else None
        start = time.perf_counter()
        net, report = fit_perception(maps, rendered["task"], None if text is None else text.embed(rendered["instruction"]),
                                     rendered["layout"], hp, params.seed)
        seconds["fit"] = round(time.perf_counter() - start, 1)
        info = {"model": layout.PERCEPTION, "dataset": d, "camera": camera, "maps": embedder.describe(),
                "task_features": list(TASK_NAMES), "perception": hp.model_dump(), "layouts_from_sim_index": LAYOUT_OFFSET,
                "labels": "the simulator's (sim only)", **({"text_encoder": text.info} if text is not None else {})}
        net.save(out / f"{layout.PERCEPTION}{layout.NETWORK_SUFFIX}", info)
        write_json(out / layout.PERCEPTION_FILE, {**info, "report": report})
    timing.record(layouts=hp.layouts, frames=len(maps), seconds=seconds)


if __name__ == "__main__":
    main()
