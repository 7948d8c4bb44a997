"""The gradio page of the demo: image → 3D (with its settings) and texturing, over a :class:`DemoBackend`.

The API endpoints (also what :mod:`gradio_client` calls): ``/preprocess`` (image → conditioning image),
``/generate`` (``image``, ``seed``, ``randomize_seed``, ``pipeline_type``, ``decimation_target``,
``texture_size``, ``more_views`` (more images of the same object, a gallery: from gradio_client a list of
``{"image": handle_file(path)}``), ``multi_image`` (how several
views condition: one of :data:`~trellis2.flow.samplers.MULTI_MODES`), ``<stage>__<control>`` for every stage of
:data:`~trellis2.pipelines.release.STAGES` and control of :data:`~trellis2.app.adapter.SAMPLER_CONTROLS` and,
for a pipeline with LoRA adapters, ``lora_scale__<stage>`` for every adapted stage (a slider each, 0: the base);
returns the seed used, the GLB shown in the viewer, the GLB to download, the conditioning image, the
run's info and the conditioning images of the more views) and, when a texturing pipeline is loaded,
``/texture`` (``mesh``, ``image``, ``seed``, ``randomize_seed``, ``texture_size``, ``more_views``,
``multi_image`` and ``tex_slat__<control>``; the same six outputs). ``texture_size`` is an integer (one of
:data:`~trellis2.app.adapter.TEXTURE_SIZES`; its decimal string is taken too).

An upload that is not a readable image is one line naming the file; uploading an image (or more views) clears
the previous result (viewer, download, run info), so a model is never shown beside images it was not made from.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional, Sequence

from PIL import Image

from trellis2.app.adapter import (MAX_SEED, SAMPLER_CONTROLS, TEXTURE_SIZES, DemoBackend,
                                  PipelinesLoadingError, TexturingUnavailableError, random_seed)
from trellis2.flow.samplers import DEFAULT_MULTI_MODE, MULTI_MODES
from trellis2.app.sessions import SessionDirs
from trellis2.pipelines import GenerationError, ImageReadError, read_image
from trellis2.ovoxel import AssetLoadError, MeshInputError
from trellis2.ovoxel.asset import SUPPORTED_SUFFIXES
from trellis2.pipelines.release import STAGES, TEXTURING_STAGES

try:
    import gradio as gr
except ImportError as exc:  # the [app] extra
    raise ImportError("the demo needs gradio: pip install -e '.[app]'") from exc

__all__ = ["build_demo", "control_name", "lora_control_name", "CACHE_CLEANUP", "image_input", "size_dropdown",
           "view_paths"]

CACHE_CLEANUP = (900, 3600)  # gradio's own file cache: every 15 min, drop files older than an hour

_STAGE_LABELS = {"sparse_structure": "Stage 1: sparse structure", "shape_slat": "Stage 2: shape",
                 "tex_slat": "Stage 3: material"}
# slider ranges (min, max, step); a pipeline default outside the range widens it
_CONTROL_RANGES = {"steps": (1, 50, 1), "guidance_strength": (0.0, 10.0, 0.1),
                   "guidance_rescale": (0.0, 1.0, 0.01), "rescale_t": (0.0, 10.0, 0.1)}
_CONTROL_LABELS = {"steps": "Steps", "guidance_strength": "Guidance strength",
                   "guidance_rescale": "Guidance rescale", "rescale_t": "Rescale t"}
_USER_ERRORS = (GenerationError, ImageReadError, TexturingUnavailableError, PipelinesLoadingError, AssetLoadError,
                MeshInputError, ValueError)


def image_input(**kwargs: Any) -> "gr.Image":
    """``gr.Image(**kwargs)`` whose unreadable upload is one line naming the file (gradio's own message is
    PIL's, with the path of gradio's cache). The instance's methods are wrapped, not subclassed: gradio writes
    a ``.pyi`` stub beside the module of every component subclass."""
    image = gr.Image(**kwargs)
    preprocess = image.preprocess

    def readable(payload: Any) -> Any:
        try:
            return preprocess(payload)
        except gr.Error:
            raise
        except (OSError, ValueError, SyntaxError) as exc:  # PIL's UnidentifiedImageError is an OSError
            name = getattr(payload, "orig_name", None) or "the upload"
            raise gr.Error(f"{name}: not a readable image (upload a PNG, JPEG or WebP file)") from exc

    image.preprocess = readable
    return image


def size_dropdown(sizes: Sequence[int], **kwargs: Any) -> "gr.Dropdown":
    """``gr.Dropdown`` of integer sizes, advertised as integers to API clients (``view_api``), which may also
    send a size as its decimal string (wrapped as :func:`image_input`)."""
    dropdown = gr.Dropdown(list(sizes), **kwargs)
    preprocess = dropdown.preprocess

    def as_int(payload: Any) -> Any:
        if isinstance(payload, str) and payload.strip().isdigit():
            payload = int(payload)
        return preprocess(payload)

    dropdown.api_info = lambda: {"type": "integer", "enum": [value for _, value in dropdown.choices]}
    dropdown.preprocess = as_int
    return dropdown


def view_paths(gallery: Optional[Sequence[Any]]) -> list[str]:
    """The file paths of an upload gallery's value (``(path, caption)`` pairs, or paths)."""
    return [item[0] if isinstance(item, (tuple, list)) else item for item in gallery or []]


def _views_input(elem_prefix: str) -> tuple["gr.Gallery", "gr.Radio", "gr.Gallery"]:
    """More views of the object (an upload gallery), their multi-image mode and their conditioning images."""
    with gr.Accordion("More views of the same object (optional)", open=False):
        more = gr.Gallery(label="More views (front, back, side, ...)", type="filepath", interactive=True,
                          file_types=["image"], columns=4, height=180, preview=False, object_fit="contain",
                          fit_columns=False, elem_id=f"{elem_prefix}more-views")
        mode = gr.Radio(list(MULTI_MODES), value=DEFAULT_MULTI_MODE, label="How several views condition",
                        info="stochastic: one view per sampler step in turn; multidiffusion: the mean over the "
                             "views at every step (slower)", elem_id=f"{elem_prefix}multi-image")
        shown = gr.Gallery(label="Their preprocessed views (what the model sees)", interactive=False, columns=4,
                           height=180, preview=False, object_fit="contain", fit_columns=False,
                           elem_id=f"{elem_prefix}preprocessed-views")
    return more, mode, shown


def _cleared_result() -> tuple:
    """The viewer, download button and run info of no result."""
    return None, gr.DownloadButton(value=None, interactive=False), None


def control_name(stage: str, control: str) -> str:
    """The keyword of one sampler control in the ``/generate`` endpoint, e.g. ``shape_slat__steps``."""
    return f"{stage}__{control}"


def lora_control_name(stage: str) -> str:
    """The keyword of a stage's LoRA scale in the ``/generate`` endpoint, e.g. ``lora_scale__shape_slat``."""
    return f"lora_scale__{stage}"


def _lora_sliders(scales: dict[str, float]) -> dict[str, Any]:
    return {lora_control_name(s): gr.Slider(0.0, max(2.0, v), value=v, step=0.05,
                                            label=f"{_STAGE_LABELS.get(s, s)}: LoRA scale",
                                            elem_id=f"lora-scale-{s}")
            for s, v in scales.items()}


def _session(sessions: SessionDirs, request: Optional[gr.Request]):
    if request is None or not request.session_hash:
        raise gr.Error("no session: reload the page")
    return sessions.path(request.session_hash)


def _slider(control: str, value: Any) -> "gr.Slider":
    lo, hi, step = _CONTROL_RANGES[control]
    return gr.Slider(min(lo, value), max(hi, value), value=value, step=step, label=_CONTROL_LABELS[control])


def _sampler_controls(stages, defaults: dict) -> dict[str, Any]:
    controls: dict[str, Any] = {}
    for stage in stages:
        gr.Markdown(f"**{_STAGE_LABELS.get(stage, stage)}**")
        with gr.Row():
            for c in SAMPLER_CONTROLS:
                controls[control_name(stage, c)] = _slider(c, defaults[stage][c])
    return controls


def _params(stages, controls: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {s: {c: controls[control_name(s, c)] for c in SAMPLER_CONTROLS if control_name(s, c) in controls}
            for s in stages}


def _wire_views(more: "gr.Gallery", shown: "gr.Gallery", preprocess_more, result: list) -> None:
    """New more views: their conditioning images shown, the previous result cleared; none: none shown."""
    more.upload(preprocess_more, inputs=[more], outputs=[shown], api_visibility="private")
    more.upload(_cleared_result, outputs=result, api_visibility="private")
    more.change(lambda views: None if not views else gr.skip(), inputs=[more], outputs=[shown],
                api_visibility="private")


def build_demo(backend: DemoBackend, sessions: SessionDirs, *, title: str = "trellis2: image to 3D") -> "gr.Blocks":
    """The page; launch it with ``.queue().launch(...)``. Generated files go to ``sessions``' folders."""
    d = backend.defaults

    def show_model_loading(progress) -> None:
        if not backend.is_loaded:
            progress(0.0, desc="loading the models (once, after the server started)")

    def preprocess(image: Optional[Image.Image]) -> Optional[Image.Image]:
        if image is None:
            return None
        try:
            return backend.preprocess(image)
        except _USER_ERRORS as exc:
            raise gr.Error(str(exc)) from exc

    def views_of(image: Optional[Image.Image], more_views: Optional[Sequence[Any]]) -> list:
        """The image followed by the more views' files, each checked readable (one line naming a bad one)."""
        views: list = [image]
        for path in view_paths(more_views):
            try:
                views.append(read_image(path))
            except ImageReadError as exc:
                raise gr.Error(f"{Path(path).name}: not a readable image (upload a PNG, JPEG or WebP file)") from exc
        return views

    def preprocess_more(more_views: Optional[Sequence[Any]]) -> list[Image.Image]:
        views = views_of(None, more_views)[1:]
        try:
            return backend.preprocess_views(views)
        except _USER_ERRORS as exc:
            raise gr.Error(str(exc)) from exc

    def generate(image: Optional[Image.Image], seed: float, randomize_seed: bool, pipeline_type: str,
                 decimation_target: float, texture_size: float, request: gr.Request,
                 progress=gr.Progress(track_tqdm=True), more_views: Optional[Sequence[Any]] = None,
                 multi_image: str = DEFAULT_MULTI_MODE, **controls: Any):
        if image is None:
            raise gr.Error("upload an image first")
        views = views_of(image, more_views)
        folder = _session(sessions, request)
        for old in folder.glob("trellis2_*"):
            old.unlink()  # the page already holds its own copy of an earlier result
        seed = random_seed() if randomize_seed else int(seed)
        show_model_loading(progress)
        lora = {s: float(controls[lora_control_name(s)]) for s in d.lora_scales if lora_control_name(s) in controls}
        try:
            out = backend.generate(views if len(views) > 1 else image, folder, seed=seed,
                                   pipeline_type=str(pipeline_type), sampler_params=_params(STAGES, controls),
                                   decimation_target=int(decimation_target), texture_size=int(texture_size),
                                   lora_scale=lora, multi_image=str(multi_image))
        except _USER_ERRORS as exc:
            raise gr.Error(f"{type(exc).__name__}: {exc}") from exc
        path = str(out.glb)
        return seed, path, gr.DownloadButton(value=path, interactive=True), out.image, out.info, out.views[1:]

    def texture(mesh: Optional[str], image: Optional[Image.Image], seed: float, randomize_seed: bool,
                texture_size: float, request: gr.Request, progress=gr.Progress(track_tqdm=True),
                more_views: Optional[Sequence[Any]] = None, multi_image: str = DEFAULT_MULTI_MODE, **controls: Any):
        if mesh is None or image is None:
            raise gr.Error("upload a mesh and an image first")
        views = views_of(image, more_views)
        folder = _session(sessions, request)
        for old in folder.glob("textured_*"):
            old.unlink()
        seed = random_seed() if randomize_seed else int(seed)
        show_model_loading(progress)
        try:
            out = backend.texture(mesh, views if len(views) > 1 else image, folder, seed=seed,
                                  sampler_params=_params(TEXTURING_STAGES, controls), texture_size=int(texture_size),
                                  multi_image=str(multi_image))
        except _USER_ERRORS as exc:
            raise gr.Error(f"{type(exc).__name__}: {exc}") from exc
        path = str(out.glb)
        return seed, path, gr.DownloadButton(value=path, interactive=True), out.image, out.info, out.views[1:]

    def end_session(request: gr.Request) -> None:
        sessions.end(request.session_hash or "")

    with gr.Blocks(title=title, analytics_enabled=False, delete_cache=CACHE_CLEANUP) as demo:
        gr.Markdown("## trellis2: image to 3D\nUpload an image (an RGBA image keeps its alpha; otherwise the "
                    "background is removed), then **Generate**. The viewer shows the textured GLB.")
        with gr.Tabs():
            with gr.Tab("Image to 3D", id="image-to-3d"):
                with gr.Row():
                    with gr.Column(scale=1):
                        image = image_input(label="Image", type="pil", image_mode=None, sources=["upload", "clipboard"],
                                         height=300, elem_id="input-image")
                        cond = gr.Image(label="Preprocessed (what the model sees)", type="pil", interactive=False,
                                        height=200, elem_id="preprocessed")
                        more_views, multi_mode, more_cond = _views_input("")
                        with gr.Row():
                            seed = gr.Number(value=0, label="Seed", precision=0, minimum=0, maximum=MAX_SEED)
                            randomize = gr.Checkbox(value=False, label="Randomize seed")
                        ptype = gr.Radio(list(d.pipeline_types), value=d.pipeline_type,
                                         label="Resolution (pipeline type)")
                        lora_sliders: dict[str, Any] = {}
                        if d.lora_scales:
                            with gr.Accordion("LoRA adapters (scale per stage; 0: the base model)", open=True):
                                lora_sliders = _lora_sliders(d.lora_scales)
                        with gr.Accordion("Sampler settings", open=False):
                            controls = _sampler_controls(STAGES, d.samplers)
                        with gr.Accordion("Export settings", open=False):
                            decimation = gr.Number(value=d.decimation_target, label="Decimation target (faces)",
                                                   precision=0, minimum=1)
                            tex_size = size_dropdown(TEXTURE_SIZES, value=d.texture_size, label="Texture size")
                        run = gr.Button("Generate", variant="primary", elem_id="generate")
                    with gr.Column(scale=1):
                        viewer = gr.Model3D(label="3D model", height=480, clear_color=(0.92, 0.92, 0.92, 1.0),
                                            elem_id="viewer")
                        download = gr.DownloadButton("Download GLB", interactive=False, elem_id="download")
                        with gr.Accordion("Run info (parameters, token counts, timings)", open=False):
                            info = gr.JSON(label="Run info", elem_id="info")
                image.upload(preprocess, inputs=[image], outputs=[cond], api_name="preprocess")
                image.upload(_cleared_result, outputs=[viewer, download, info], api_visibility="private")
                image.clear(lambda: None, outputs=[cond], api_visibility="private")
                _wire_views(more_views, more_cond, preprocess_more, [viewer, download, info])
                run.click(generate, inputs=[image, seed, randomize, ptype, decimation, tex_size],
                          inputs_kwargs={"more_views": more_views, "multi_image": multi_mode, **controls,
                                         **lora_sliders},
                          outputs=[seed, viewer, download, cond, info, more_cond],
                          api_name="generate", concurrency_id="pipeline", concurrency_limit=1)
            with gr.Tab("Texturing", id="texturing"):
                td = backend.texturing_defaults
                if td is not None:
                    gr.Markdown("Texture a mesh after an image: the mesh keeps its geometry and UVs (xatlas ones "
                                "when it has none) and gets baked PBR textures.")
                    with gr.Row():
                        with gr.Column(scale=1):
                            t_mesh = gr.File(label=f"Mesh ({', '.join(SUPPORTED_SUFFIXES)})",
                                             file_types=list(SUPPORTED_SUFFIXES), type="filepath",
                                             elem_id="texturing-mesh")
                            t_image = image_input(label="Image", type="pil", image_mode=None,
                                               sources=["upload", "clipboard"], height=300, elem_id="texturing-image")
                            t_cond = gr.Image(label="Preprocessed (what the model sees)", type="pil",
                                              interactive=False, height=200)
                            t_more, t_mode, t_more_cond = _views_input("texturing-")
                            with gr.Row():
                                t_seed = gr.Number(value=0, label="Seed", precision=0, minimum=0, maximum=MAX_SEED)
                                t_randomize = gr.Checkbox(value=False, label="Randomize seed")
                            with gr.Accordion("Sampler settings", open=False):
                                t_controls = _sampler_controls(TEXTURING_STAGES, td.samplers)
                            t_size = size_dropdown(TEXTURE_SIZES, value=td.texture_size, label="Texture size")
                            t_run = gr.Button("Texture", variant="primary", elem_id="texture")
                        with gr.Column(scale=1):
                            t_viewer = gr.Model3D(label="Textured model", height=480,
                                                  clear_color=(0.92, 0.92, 0.92, 1.0), elem_id="texturing-viewer")
                            t_download = gr.DownloadButton("Download GLB", interactive=False,
                                                           elem_id="texturing-download")
                            with gr.Accordion("Run info", open=False):
                                t_info = gr.JSON(label="Run info")
                    t_image.upload(preprocess, inputs=[t_image], outputs=[t_cond], api_visibility="private")
                    for upload in (t_image.upload, t_mesh.upload):
                        upload(_cleared_result, outputs=[t_viewer, t_download, t_info], api_visibility="private")
                    _wire_views(t_more, t_more_cond, preprocess_more, [t_viewer, t_download, t_info])
                    t_run.click(texture, inputs=[t_mesh, t_image, t_seed, t_randomize, t_size],
                                inputs_kwargs={"more_views": t_more, "multi_image": t_mode, **t_controls},
                                outputs=[t_seed, t_viewer, t_download, t_cond, t_info, t_more_cond],
                                api_name="texture", concurrency_id="pipeline", concurrency_limit=1)
                else:
                    gr.Markdown("### Texturing is not available\nThe pipeline folder has no texturing pipeline "
                                "(`texturing_pipeline.json` or `.yaml`), or the demo was started with "
                                "`--no-texturing`, so this tab cannot texture a mesh. Image to 3D (first tab) "
                                "generates textured models.", elem_id="texturing-unavailable")
        demo.unload(end_session)
    return demo
