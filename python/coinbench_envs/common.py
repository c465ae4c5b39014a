"""What the three domains share: the renderer, observation assembly, dispatch."""

import importlib

import numpy as np

DOMAINS = {
    "adroit": "coinbench_envs.adroit",
    "metaworld": "coinbench_envs.metaworld_tasks",
    "dmc": "coinbench_envs.dmc",
}


def camera_names(model):
    """The names of `model`'s cameras, in id order (unnamed ones as `#id`)."""
    import mujoco

    names = []
    for i in range(model.ncam):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i)
        names.append(name if name else f"#{i}")
    return names


def check_camera(model, camera, where):
    """Raises a clear error unless `camera` (a name or an index) is one of `model`'s cameras."""
    import mujoco

    if isinstance(camera, bool) or not isinstance(camera, (str, int)):
        raise ValueError(f"{where}: camera must be a name or an index, got {camera!r}")
    if isinstance(camera, str):
        found = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera) >= 0
    else:
        found = 0 <= camera < model.ncam
    if not found:
        names = camera_names(model)
        have = f"its cameras are {', '.join(names)} (indices 0..{len(names) - 1})" if names else "it has no cameras"
        raise ValueError(f"{where}: the scene has no camera {camera!r}; {have}")


def frame_size(render):
    """(height, width) of the frames `render` (render settings) makes: the frame's, or
    its centre's with `crop_viewport` (what the harness's `RenderSettings::frame_size` says)."""
    crop = render.get("crop_viewport")
    if crop is not None:
        return int(crop), int(crop)
    return int(render["height"]), int(render["width"])


def narrow_frustum(scene, vertical, horizontal):
    """Narrows the frustum of both of `scene`'s eyes to its centre: the vertical extent by
    `vertical`, an explicit horizontal one (`frustum_width`, set by cameras with
    intrinsics) by `horizontal`.

    `mjv_updateScene` sets the frustum from the camera's fovy (top = near·tan(fovy/2));
    `mjr_render` derives the half-width from the viewport's aspect when `frustum_width`
    is 0, so a square viewport of a square frame needs only the vertical change. The
    frustum's middle stays put: the crop is the frame's centre.
    """
    for eye in scene.camera:
        middle = 0.5 * (eye.frustum_top + eye.frustum_bottom)
        half = 0.5 * (eye.frustum_top - eye.frustum_bottom) * vertical
        eye.frustum_bottom, eye.frustum_top = middle - half, middle + half
        eye.frustum_width *= horizontal


class FrameRenderer:
    """One `mujoco.Renderer` per env, drawing into a fixed uint8 buffer.

    Render quality settings change the picture, so they are applied here, once, and
    reported back (`applied`) so that demos and evaluation can be checked against
    each other. Shadow map size and multisampling live on the model and must be set
    before the GL context exists; shadows and reflections are scene flags.
    """

    def __init__(self, model, render, camera, rotate_180):
        import mujoco

        self._mujoco = mujoco
        width, height = int(render["width"]), int(render["height"])
        # `crop_viewport` (c): draw only the centre c×c of the width×height frame. The
        # frustum is narrowed by c/height (vertically; the width follows from the square
        # viewport's aspect), so that tan(fovy'/2) = tan(fovy/2)·c/height and pixel j of
        # the viewport has its centre on the ray of pixel j + (height − c)/2 of the full
        # frame: the same picture as render-then-crop, at (c/height)² of the raster work.
        crop = render.get("crop_viewport")
        self._narrowing = None
        if crop is not None:
            crop = int(crop)
            if not (0 < crop <= min(width, height)) or (width - crop) % 2 or (height - crop) % 2:
                raise ValueError(f"crop_viewport {crop} is not a centred crop of a {width}×{height} frame")
            self._narrowing = (crop / height, crop / width)
            width = height = crop
        if render.get("shadow_size") is not None:
            model.vis.quality.shadowsize = int(render["shadow_size"])
        if render.get("offsamples") is not None:
            model.vis.quality.offsamples = int(render["offsamples"])
        self.renderer = mujoco.Renderer(model, height, width)
        flags = self.renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 1 if render.get("shadows", True) else 0
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 1 if render.get("reflections", True) else 0
        self.camera = camera
        self.rotate_180 = bool(rotate_180)
        self.pixels = np.zeros((height, width, 3), dtype=np.uint8)
        self._scratch = np.zeros_like(self.pixels)

    def render(self, data):
        self.renderer.update_scene(data, camera=self.camera)
        if self._narrowing is not None:
            narrow_frustum(self.renderer.scene, *self._narrowing)
        if self.rotate_180:
            # MetaWorld's corner camera looks at the table upside down.
            self.renderer.render(out=self._scratch)
            np.copyto(self.pixels, self._scratch[::-1, ::-1])
        else:
            self.renderer.render(out=self.pixels)
        return self.pixels

    def close(self):
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None


class TaskEnv:
    """Base class of the domain adapters: horizon, action checks, observation dict.

    Subclasses implement `_reset(seed)`, `_step(action) -> (reward, success, terminated)`,
    `_proprio()`, `_state()`, `physics_state()`, and set `self.model`/`self.data`
    before calling `_init_renderer`.
    """

    def __init__(self, spec, render):
        self.spec = spec
        self.task_id = spec["id"]
        self.horizon = int(spec["horizon"])
        self.action_dim = int(spec["action_dim"])
        self.proprio_dim = int(spec["proprio"]["dim"])
        self.render_settings = None if render is None else dict(render)
        self.t = 0
        self.frames = None
        # Off for an actor that never reads frames (random actions): MuJoCo's renderer
        # only reads the physics, so the episode is the same with or without frames.
        self.rendering = True

    def _init_renderer(self, model):
        # The camera is checked even without rendering, so a spec naming a camera the
        # scene lacks fails at once, saying which cameras there are.
        check_camera(model, self.spec["camera"], f"{self.task_id} ({self.spec.get('env_id', self.spec['domain'])})")
        # `render=None` makes a state-only env (expert training): no GL context at all.
        if self.render_settings is not None:
            self.frames = FrameRenderer(model, self.render_settings, self.spec["camera"], self.spec["rotate_180"])

    def _obs(self):
        return {
            "pixels": None if self.frames is None or not self.rendering else self.frames.render(self.data),
            "proprio": np.asarray(self._proprio(), dtype=np.float32),
            "state": np.asarray(self._state(), dtype=np.float64),
        }

    def reset(self, seed):
        self.t = 0
        self._reset(int(seed))
        return self._obs()

    def step(self, action):
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape[0] != self.action_dim:
            raise ValueError(f"{self.task_id}: action has {action.shape[0]} values, the task takes {self.action_dim}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"{self.task_id}: action contains NaN or infinity: {action.tolist()}")
        reward, success, terminated = self._step(action)
        self.t += 1
        done = bool(terminated) or self.t >= self.horizon
        # `terminated` (a true end of the task) differs from reaching the horizon for
        # value bootstrapping in expert training.
        return self._obs(), float(reward), done, {"success": bool(success), "terminated": bool(terminated)}

    def close(self):
        if self.frames is not None:
            self.frames.close()


def make(spec, render):
    """The adapter for `spec` (a parsed envs/TASK.json) rendering with `render` (None: state only)."""
    domain = spec["domain"]
    if domain not in DOMAINS:
        raise ValueError(f"unknown domain {domain!r}; known: {sorted(DOMAINS)}")
    module = importlib.import_module(DOMAINS[domain])
    return module.Env(spec, render)


def gl_info():
    """The OpenGL context MuJoCo renders with here: vendor, renderer and version as the
    driver names them ("llvmpipe" is Mesa's CPU rasteriser, "NVIDIA ..." a GPU), and the
    MUJOCO_GL backend and EGL device asked for."""
    import os

    import mujoco

    context = mujoco.GLContext(16, 16)
    context.make_current()
    try:
        from OpenGL import GL

        names = {"vendor": GL.GL_VENDOR, "renderer": GL.GL_RENDERER, "version": GL.GL_VERSION}
        info = {key: GL.glGetString(name).decode() for key, name in names.items()}
    finally:
        context.free()
    info["backend"] = os.environ.get("MUJOCO_GL", "")
    info["egl_device"] = os.environ.get("MUJOCO_EGL_DEVICE_ID")
    return info
