"""Offscreen OpenGL rendering of a scene into an RGB image and exact metric depth.

The camera's optical frame (x right, y down, z forward) is used directly as the GL eye
frame, and the projection is built from K so that pixel (u, v)'s centre is where
x/z * fx + cx = u. Because image rows then run the way GL window rows do, row 0 of the
read-back is the image's top row: no flip, and the triangle winding is mirrored, which
does not matter as nothing is culled.

Depth is not read from the z-buffer: the fragment shader writes the camera-frame z into
a float32 colour attachment, interpolated perspective-correctly at the pixel centre, so
back-projecting a pixel with its depth lands on the surface that was drawn there.
Shading depends on the surface point and its normal only, never on the viewpoint, so a
point has the same colour in every view (a per-point colour map relies on that).
"""
from __future__ import annotations

import threading
from contextlib import contextmanager

import moderngl
import numpy as np

from ..geometry import invert
from ..rig import CameraModel
from .scenes import VERTEX_FLOATS, Scene

NEAR_M = 0.05
FAR_M = 20.0
_MAX_LIGHTS = 4

_VERTEX_SHADER = """
#version 330
uniform mat4 cam_from_world;
uniform mat4 clip_from_cam;
in vec3 in_position;
in vec3 in_normal;
in vec2 in_uv;
in vec3 in_tint;
in float in_layer;
out vec3 v_world;
out vec3 v_normal;
out vec2 v_uv;
out vec3 v_tint;
flat out float v_layer;
out float v_depth;
void main() {
    vec4 cam = cam_from_world * vec4(in_position, 1.0);
    gl_Position = clip_from_cam * cam;
    v_world = in_position;
    v_normal = in_normal;
    v_uv = in_uv;
    v_tint = in_tint;
    v_layer = in_layer;
    v_depth = cam.z;
}
"""

_FRAGMENT_SHADER = """
#version 330
uniform sampler2DArray textures;
uniform int light_count;
uniform vec3 light_position[%(lights)d];
uniform float light_power[%(lights)d];
uniform float ambient;
in vec3 v_world;
in vec3 v_normal;
in vec2 v_uv;
in vec3 v_tint;
flat in float v_layer;
in float v_depth;
layout(location = 0) out vec4 out_colour;
layout(location = 1) out float out_depth;
void main() {
    // Mirrored repetition hides the seams of textures that do not tile (and is the
    // identity on [0, 1], where stretched pictures live); the gradients of the unfolded
    // coordinates keep mip selection smooth across the folds.
    vec2 uv = 1.0 - abs(mod(v_uv, 2.0) - 1.0);
    vec3 albedo = textureGrad(textures, vec3(uv, v_layer), dFdx(v_uv), dFdy(v_uv)).rgb * v_tint;
    vec3 n = normalize(v_normal);
    // Hemispherical ambient: surfaces facing up get more of the room's bounced light.
    float light = ambient * (0.9 + 0.1 * n.z);
    for (int i = 0; i < light_count; ++i) {
        vec3 to_light = light_position[i] - v_world;
        float r2 = dot(to_light, to_light);
        light += light_power[i] * max(dot(n, to_light * inversesqrt(r2)), 0.0) / (1.0 + 0.15 * r2);
    }
    out_colour = vec4(albedo * light, 1.0);
    out_depth = v_depth;
}
""" % {"lights": _MAX_LIGHTS}

_shared_context: moderngl.Context | None = None
_context_lock = threading.RLock()


@contextmanager
def gl_context():
    """The process's one headless GL context, current in the calling thread while held.

    One context, because creating them is slow and drivers limit how many exist; a lock
    and making it current on entry, because a GL context is current in one thread at a
    time and a simulator may be driven from a worker thread.
    """
    global _shared_context
    with _context_lock:
        if _shared_context is None:
            try:
                _shared_context = moderngl.create_standalone_context(backend="egl")
            except Exception:
                # No EGL (e.g. a desktop without libEGL): the platform default may still work.
                _shared_context = moderngl.create_standalone_context()
        with _shared_context:
            yield _shared_context


def projection_from_intrinsics(K: np.ndarray, width: int, height: int,
                               near: float = NEAR_M, far: float = FAR_M) -> np.ndarray:
    """4x4 clip-from-camera matrix for the optical frame that reproduces K exactly.

    NDC x = -1 is the left edge of pixel 0 (u = -0.5) and +1 the right edge of pixel
    W-1 (u = W - 0.5), so ndc_x = (2u + 1) / W - 1 with u = fx x/z + cx; likewise for v,
    which GL's window y follows directly (see the module docstring). z maps [near, far]
    to [-1, 1] as in any GL perspective matrix; only the depth test uses it.
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    return np.array([
        [2.0 * fx / width, K[0, 1] * 2.0 / width, (2.0 * cx + 1.0) / width - 1.0, 0.0],
        [0.0, 2.0 * fy / height, (2.0 * cy + 1.0) / height - 1.0, 0.0],
        [0.0, 0.0, (far + near) / (far - near), -2.0 * far * near / (far - near)],
        [0.0, 0.0, 1.0, 0.0],
    ])


class SceneRenderer:
    """Uploads a scene's geometry and textures once; `render` then draws any camera pose."""

    def __init__(self, scene: Scene):
        if scene.vertices.ndim != 2 or scene.vertices.shape[1] != VERTEX_FLOATS:
            raise ValueError(f"scene {scene.name!r}: vertices must be (N, {VERTEX_FLOATS}), "
                             f"got {scene.vertices.shape}")
        if len(scene.lights) > _MAX_LIGHTS:
            raise ValueError(f"scene {scene.name!r} has {len(scene.lights)} lights, at most {_MAX_LIGHTS}")
        self.scene = scene
        self._targets: dict[tuple[int, int], moderngl.Framebuffer] = {}
        with gl_context() as ctx:
            self._program = ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
            self._vbo = ctx.buffer(np.ascontiguousarray(scene.vertices, np.float32).tobytes())
            self._vao = ctx.vertex_array(self._program, [(
                self._vbo, "3f 3f 2f 3f 1f", "in_position", "in_normal", "in_uv", "in_tint", "in_layer")])
            layers, size = scene.textures.shape[0], scene.textures.shape[1]
            self._textures = ctx.texture_array((size, size, layers), 3,
                                               np.ascontiguousarray(scene.textures).tobytes())
            self._textures.build_mipmaps()
            self._textures.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
            self._textures.anisotropy = 8.0
            self._textures.repeat_x = self._textures.repeat_y = False
            self._set_lights()

    def _set_lights(self) -> None:
        positions = np.zeros((_MAX_LIGHTS, 3), np.float32)
        powers = np.zeros(_MAX_LIGHTS, np.float32)
        for i, light in enumerate(self.scene.lights):
            positions[i], powers[i] = light.position, light.power
        self._program["light_count"].value = len(self.scene.lights)
        self._program["light_position"].write(positions.tobytes())
        self._program["light_power"].write(powers.tobytes())
        self._program["ambient"].value = float(self.scene.ambient)

    def _target(self, ctx: moderngl.Context, width: int, height: int) -> moderngl.Framebuffer:
        key = (width, height)
        if key not in self._targets:
            colour = ctx.renderbuffer(key, components=4)
            depth = ctx.renderbuffer(key, components=1, dtype="f4")
            self._targets[key] = ctx.framebuffer([colour, depth], ctx.depth_renderbuffer(key))
        return self._targets[key]

    def render(self, camera: CameraModel, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rgb HxWx3 uint8, depth HxW float32 metres, 0 where nothing was hit) for a camera pose."""
        width, height = camera.width, camera.height
        # GL matrices are column-major: numpy's row-major bytes of M.T are M in GL order.
        cam_from_world = invert(np.asarray(T_world_cam, np.float64)).T.astype(np.float32)
        clip_from_cam = projection_from_intrinsics(camera.K, width, height).T.astype(np.float32)
        with gl_context() as ctx:
            fbo = self._target(ctx, width, height)
            fbo.use()
            fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
            ctx.enable(moderngl.DEPTH_TEST)
            ctx.disable(moderngl.CULL_FACE)
            self._program["cam_from_world"].write(cam_from_world.tobytes())
            self._program["clip_from_cam"].write(clip_from_cam.tobytes())
            self._textures.use(0)
            self._program["textures"].value = 0
            self._vao.render(moderngl.TRIANGLES)
            rgb = fbo.read(components=3, attachment=0)
            depth = fbo.read(components=1, attachment=1, dtype="f4")
        return (np.frombuffer(rgb, np.uint8).reshape(height, width, 3).copy(),
                np.frombuffer(depth, np.float32).reshape(height, width).copy())

    def release(self) -> None:
        """Free the GL objects now rather than at garbage collection (the context stays)."""
        with gl_context():
            for fbo in self._targets.values():
                for attachment in (*fbo.color_attachments, fbo.depth_attachment):
                    attachment.release()
                fbo.release()
            self._targets.clear()
            for obj in (self._vao, self._vbo, self._textures, self._program):
                obj.release()
