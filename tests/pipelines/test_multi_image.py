"""Multi-image conditioning on the tiny random pipeline: copies of one image give the single-image GLB in both
modes, the conditional passes per stage (``stochastic``: ``steps`` whatever N, the counter restarting at each
stage and cascade pass; ``multidiffusion``: one N-fold pass plus one unconditional per guided step), the
order of the views, texturing from several views, and the CLI's list and per-folder inputs."""

from __future__ import annotations

import json

import pytest
import torch
import trimesh

from trellis2.flow import MULTI_MODES, time_grid
from trellis2.pipelines import TexturingPipeline
from trellis2.pipelines.release import STAGES
from trellis2.pipelines.stages import multi_image_modes

FLOW_KEYS = {"sparse_structure": ["sparse_structure_flow_model"],
             "shape_slat": ["shape_slat_flow_model_512", "shape_slat_flow_model_1024"],
             "tex_slat": ["tex_slat_flow_model_512", "tex_slat_flow_model_1024"]}


def _glb(pipe, result, path):
    pipe.export_glb(result, path, decimation_target=5000, texture_size=64, progress=False)
    return path.read_bytes()


@pytest.mark.parametrize("mode", MULTI_MODES)
def test_copies_of_one_image_give_the_single_image_result(tiny_pipeline, make_image, tmp_path, mode,
                                                          one_torch_thread):
    image = make_image(seed=1)
    single = tiny_pipeline.run(image, pipeline_type="512", seed=2, progress=False)
    for n in (2, 3):
        copies = tiny_pipeline.run([image] + [image.copy()] * (n - 1), pipeline_type="512", seed=2, progress=False,
                                   multi_image=mode)
        assert copies.info["views"] == n and set(copies.info["multi_image"].values()) == {mode}
        if mode == "stochastic":  # the very passes of the single image
            assert _glb(tiny_pipeline, copies, tmp_path / f"{n}.glb") == _glb(tiny_pipeline, single, tmp_path / "1.glb")
            continue
        # multidiffusion: the N-fold forward's matrix products round differently from the single image's
        assert torch.equal(copies.ovoxel.coords, single.ovoxel.coords) and copies.faces.shape == single.faces.shape
        diff = (copies.vertices - single.vertices).abs().max().item()
        colour = max((copies.ovoxel.attrs[k].int() - single.ovoxel.attrs[k].int()).abs().max().item()
                     for k in single.ovoxel.attrs)
        print(f"\nmultidiffusion, {n} copies vs the single image: vertices within {diff:.1e}, attributes within "
              f"{colour}/255")
        assert diff < 1e-5 and colour <= 1
    other = tiny_pipeline.run([image, make_image(seed=7)], pipeline_type="512", seed=2, progress=False,
                              multi_image=mode)
    assert _glb(tiny_pipeline, other, tmp_path / "c.glb") != _glb(tiny_pipeline, single, tmp_path / "1.glb")


class FlowCalls:
    """Forward pre-hooks on the pipeline's flows: per call, the flow's stage and which view (by its tokens,
    ``None`` for the null condition) each condition row is."""

    def __init__(self, pipe, views_tokens: dict[int, list[torch.Tensor]]):
        self.tokens, self.calls, self.hooks = views_tokens, [], []
        seen = {}
        for stage, keys in FLOW_KEYS.items():
            for key in keys:
                module = pipe.models[key]
                if id(module) in seen:  # the tiny pipeline may share one module between the 512 and 1024 keys
                    continue
                seen[id(module)] = stage
                self.hooks.append(module.register_forward_pre_hook(self._hook(stage)))

    def _which(self, row: torch.Tensor):
        if not row.any():
            return None
        for size, views in self.tokens.items():
            for i, tok in enumerate(views):
                if tok.shape == row.shape and torch.equal(tok, row):
                    return i
        raise AssertionError("a condition row that is no view's tokens")

    def _hook(self, stage):
        def hook(module, args):
            self.calls.append((stage, [self._which(row[None]) for row in args[2]]))
        return hook

    def close(self):
        for h in self.hooks:
            h.remove()


def _views_tokens(pipe, images):
    views = pipe._prepare_images(images, True)
    size = pipe.conditioner.image_size
    return {size: pipe._condition(views, size), 2 * size: pipe._condition(views, 2 * size)}


def _passes(calls, stage):
    return [views for s, views in calls if s == stage]


def test_conditional_passes_per_stage_and_the_counter_restarting(tiny_pipeline, make_image, one_torch_thread):
    images = [make_image(seed=s) for s in (1, 2, 3)]
    recorder = FlowCalls(tiny_pipeline, _views_tokens(tiny_pipeline, images))
    specs = {s: tiny_pipeline.sampler_for(s).params for s in STAGES}
    guided = {s: [p["guidance_strength"] != 1.0 and p["guidance_interval"][0] <= t <= p["guidance_interval"][1]
                  for t in time_grid(p["steps"], p["rescale_t"])[:-1]] for s, p in specs.items()}
    try:
        tiny_pipeline.run(images, pipeline_type="1024_cascade", seed=0, progress=False, multi_image="stochastic")
        stochastic = list(recorder.calls)
        recorder.calls.clear()
        tiny_pipeline.run(images, pipeline_type="1024_cascade", seed=0, progress=False, multi_image="multidiffusion")
        md = list(recorder.calls)
    finally:
        recorder.close()
    print(f"\nguided steps {guided}\nstochastic {stochastic}\nmultidiffusion {md}")
    assert any(guided["sparse_structure"]) and not any(guided["tex_slat"])  # the official settings
    # stochastic: one batched (conditional, null) forward per guided step, view k mod 3 at step k, per pass
    for stage, n_passes in (("sparse_structure", 1), ("shape_slat", 2), ("tex_slat", 1)):
        one_pass = [[k % 3, None] if g else [k % 3] for k, g in enumerate(guided[stage])]
        assert _passes(stochastic, stage) == one_pass * n_passes, stage  # the cascade pass starts from view 0
    # multidiffusion: one forward of the 3 views per step, one null forward per guided step (none at w = 1)
    for stage, n_passes in (("sparse_structure", 1), ("shape_slat", 2), ("tex_slat", 1)):
        one_pass = []
        for g in guided[stage]:
            one_pass += [[0, 1, 2], [None]] if g else [[0, 1, 2]]
        assert _passes(md, stage) == one_pass * n_passes, stage


def test_multidiffusion_does_not_depend_on_the_order_of_the_views(tiny_pipeline, make_image, one_torch_thread):
    a, b, c = (make_image(seed=s) for s in (1, 4, 5))
    runs = [tiny_pipeline.run(views, pipeline_type="512", seed=3, progress=False, multi_image="multidiffusion")
            for views in ([a, b, c], [c, a, b])]
    first, second = (r.ovoxel for r in runs)
    assert torch.equal(first.coords, second.coords)
    diff = (runs[0].vertices - runs[1].vertices).abs().max().item()
    colour = (first.attrs["base_color"].int() - second.attrs["base_color"].int()).abs().max().item()
    print(f"\nmultidiffusion, views [a, b, c] vs [c, a, b]: vertices differ by {diff:.2e}, base colour by {colour}/255")
    assert diff < 1e-4 and colour <= 1


def test_per_stage_modes_and_bad_modes():
    assert multi_image_modes(None, STAGES) == dict.fromkeys(STAGES, "stochastic")
    assert multi_image_modes({"mode": "multidiffusion", "tex_slat": "stochastic", "shape_slat": None}, STAGES) == {
        "sparse_structure": "multidiffusion", "shape_slat": "multidiffusion", "tex_slat": "stochastic"}
    with pytest.raises(ValueError, match="multi_image.shape_slat"):
        multi_image_modes({"shape_slat": "mean"}, STAGES)
    with pytest.raises(ValueError, match="unknown key"):
        multi_image_modes({"material": "stochastic"}, STAGES)


@pytest.fixture(scope="module")
def texturing(tiny_pipeline_dir):
    return TexturingPipeline.from_pretrained(tiny_pipeline_dir)


@pytest.fixture(scope="module")
def box_mesh(tmp_path_factory):
    path = tmp_path_factory.mktemp("mesh") / "box.obj"
    trimesh.creation.box(extents=(1.0, 0.6, 0.4)).export(path)
    return path


@pytest.mark.parametrize("mode", MULTI_MODES)
def test_texturing_from_copies_gives_the_single_image_textures(texturing, box_mesh, make_image, tmp_path, mode,
                                                               one_torch_thread):
    image = make_image(seed=1)
    results = [texturing.run(box_mesh, views, seed=1, texture_size=64, progress=False, multi_image=mode)
               for views in (image, [image, image.copy()], [image, make_image(seed=6)])]
    assert results[1].info["views"] == 2 and results[1].info["multi_image"] == {"tex_slat": mode}
    colours = [r.ovoxel.attrs["base_color"].int() for r in results]
    if mode == "stochastic":
        glbs = []
        for i, r in enumerate(results[:2]):
            texturing.export_glb(r, tmp_path / f"{i}.glb", progress=False)
            glbs.append((tmp_path / f"{i}.glb").read_bytes())
        assert glbs[0] == glbs[1]
    assert (colours[1] - colours[0]).abs().max() <= 1  # multidiffusion: to rounding of the 2-fold forward
    assert (colours[2] - colours[0]).abs().max() > 1


def _compose(*overrides):
    from hydra import compose, initialize_config_dir

    from trellis2.generate import CONFIG_DIR

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(config_name="generate", overrides=list(overrides))


_FAST = ("threads=1", "progress=false", "preview=false", "texture_size=64", "decimation_target=5000", "type=512",
         "samplers.sparse_structure.steps=1", "samplers.shape_slat.steps=1", "samplers.tex_slat.steps=1")


def test_cli_takes_a_list_of_views_and_one_object_per_subfolder(tiny_pipeline_dir, tmp_path, make_image):
    from trellis2.generate.runner import run

    objects = tmp_path / "objects"
    for name, seeds in (("chair", (1, 2)), ("lamp", (3,))):
        (objects / name).mkdir(parents=True)
        for s in seeds:
            make_image(seed=s).save(objects / name / f"view{s}.png")
    (objects / "empty").mkdir()
    out = tmp_path / "out"
    views = [objects / "chair" / "view1.png", objects / "chair" / "view2.png"]
    assert run(_compose(f"image=[{views[0]},{views[1]}]", f"pipeline={tiny_pipeline_dir}", f"output={out}",
                        "multi_image.mode=multidiffusion", "multi_image.tex_slat=stochastic", *_FAST)) == 0
    record = json.loads((out / "view1.json").read_text())
    assert record["image"] == [str(v) for v in views] and record["views"] == 2
    assert record["multi_image"] == {"sparse_structure": "multidiffusion", "shape_slat": "multidiffusion",
                                     "tex_slat": "stochastic"}
    # every preprocessed view is kept, in the given order
    assert sorted(p.name for p in out.iterdir()) == ["view1.glb", "view1.json", "view1_input.png", "view1_input_2.png"]
    assert record["outputs"]["input"] == ["view1_input.png", "view1_input_2.png"]
    folders = tmp_path / "folders"
    assert run(_compose(f"image={objects}", "multi_image.per_folder=true", f"pipeline={tiny_pipeline_dir}",
                        f"output={folders}", *_FAST)) == 0
    assert sorted(p.name for p in folders.iterdir()) == ["chair.glb", "chair.json", "chair_input.png", "chair_input_2.png",
                                                         "lamp.glb", "lamp.json", "lamp_input.png"]
    chair = json.loads((folders / "chair.json").read_text())
    assert chair["image"] == [str(v) for v in views] and chair["multi_image"]["shape_slat"] == "stochastic"
    # the same views from the list and from the folder (sorted by name), the same modes: the same object
    again = tmp_path / "again"
    assert run(_compose(f"image=[{views[0]},{views[1]}]", f"pipeline={tiny_pipeline_dir}", f"output={again}",
                        *_FAST)) == 0
    assert (again / "view1.glb").read_bytes() == (folders / "chair.glb").read_bytes()


def test_cli_multi_image_errors_exit_2(tiny_pipeline_dir, tmp_path, capsys, make_image, box_mesh):
    from trellis2.generate.runner import run

    make_image().save(tmp_path / "a.png")
    base = (f"pipeline={tiny_pipeline_dir}", f"output={tmp_path / 'out'}")
    assert run(_compose(f"image={tmp_path / 'a.png'}", "multi_image.mode=mean", *base)) == 2
    assert "multi_image.mode" in capsys.readouterr().err
    assert run(_compose(f"image={tmp_path / 'a.png'}", "multi_image.per_folder=true", *base)) == 2
    assert "per_folder" in capsys.readouterr().err
    assert run(_compose(f"image=[{tmp_path / 'a.png'},{tmp_path / 'b.png'}]", *base)) == 2
    assert "b.png" in capsys.readouterr().err
    assert run(_compose(f"image={tmp_path}", "multi_image.per_folder=true", *base)) == 2  # no subfolder with images
    assert "subfolder" in capsys.readouterr().err
    assert run(_compose(f"mesh={box_mesh}", f"image={tmp_path / 'a.png'}", "multi_image.shape_slat=multidiffusion",
                        *base)) == 2
    assert "tex_slat only" in capsys.readouterr().err


def test_cli_textures_a_mesh_after_a_list_of_views(tiny_pipeline_dir, tmp_path, make_image, box_mesh):
    from trellis2.generate.runner import run

    for s in (1, 2):
        make_image(seed=s).save(tmp_path / f"v{s}.png")
    out = tmp_path / "out"
    assert run(_compose(f"mesh={box_mesh}", f"image=[{tmp_path / 'v1.png'},{tmp_path / 'v2.png'}]",
                        f"pipeline={tiny_pipeline_dir}", f"output={out}", "multi_image.mode=multidiffusion",
                        "threads=1", "progress=false", "preview=false", "texture_size=64",
                        "samplers.tex_slat.steps=1")) == 0
    record = json.loads((out / "box.json").read_text())
    assert record["status"] == "ok" and record["views"] == 2 and record["multi_image"] == {"tex_slat": "multidiffusion"}
