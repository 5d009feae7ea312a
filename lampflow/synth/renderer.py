"""Frame rendering of a synthetic scene, with per-frame ground truth.

One flat-shaded render per frame (through the shared :mod:`lampflow.render`, EGL)
gives the radiance channels (see :mod:`lampflow.synth.build`) and the depth buffer;
a depth-only render (pixel-centre depth) gives the ground truth's occlusion test.
Post-processing adds specular lamp reflections on glossy planes and the camera
effects (:mod:`lampflow.synth.effects`).

Ground truth per frame and lamp (docs/CONTRACTS.md §5): ``visible_fraction`` = the
part of the lit emitter polygon the camera sees in the output image: (area of the
polygon inside the output image) / (its full area), computed exactly on the polygon
(shapely; the image border mapped onto the render canvas through the distortion),
times the share of the polygon's pixels (those whose centre it contains) that are not
occluded. A pixel is not occluded when the depth at its centre (a depth-only render:
the colour pass's depth is one multisample's, ≈ 0.4 px off) is not nearer than the
emitter plane along its ray by more than 1 mm + 2e-5·z² (the depth buffer's
resolution with a wide margin). The border term is geometric because a pixel count
over-counts thin polygons: a 3 px band touches 4–5 pixel rows (lab s202 L018 showed
1.0 with 15 % outside); the pixels by centre estimate the area without bias. The
polygon is the emitter as rendered: the catalogue polygon, or for a luminaire whose
emissive surface is recessed behind louvres (model_4: the reflector 40 mm up the
cavity, ``build._emissive_depth``) that surface, so its own louvre blades and cavity
walls count as occlusion like any other object: ≈ 0.95 seen from straight below (the
2 mm blades), what the blades let through between (≈ 0.35 at 35° along the lamp
from 1.6 m), 0 below the cut-off (≈ 28° above the emitter plane along the lamp,
≈ 14° across it); a flush emitter's own bezel likewise hides a strip at grazing views.
``gain`` = the lamp's emitter radiance in that frame relative
to its own steady radiance (the flicker multiplier of a failing tube,
``LampInstance.flicker``, 0.05–1; 1 for every steady lamp, dim ones included).
``distance_m`` = camera centre to emitter centre; ``elevation_deg`` = angle of the
line of sight above the (horizontal) ceiling plane. ``emitter_px`` = the catalogue
emitter corners, in catalogue order, projected with the exact pose and the camera's
distortion (they may fall outside the image). A row is written for every lamp whose
emitter is in front of the camera and overlaps the image (visible_fraction may be 0:
occluded); a lamp partly behind the camera plane (a corner with z < 5 cm) gets no row.
"""
from __future__ import annotations

import json

import cv2
import numpy as np
from shapely import contains_xy
from shapely.geometry import Polygon

from .. import render as shared_render
from ..camera import Camera
from ..transforms import invert, transform_points
from . import effects
from .build import E_MAX, MeshBuilder, build_lamps, build_prop, build_room

MARGIN_PX = 28          # render canvas margin so that the distorted image is fully covered
EXPOSURE_S = 1.0 / 60   # shutter time (motion blur)
R_LEVELS, G_LEVELS = 48, 32   # colour quantisation of the material groups (build.MeshBuilder.groups)


class SceneRenderer:
    """Builds the scene once, then renders frame i from the exact camera pose T_W_C."""

    def __init__(self, spec, catalogue, cam: Camera, rng, n_frames: int):
        pyrender = shared_render.pyrender
        self.spec, self.catalogue, self.cam = spec, catalogue, cam
        mb = MeshBuilder()
        for room in spec.rooms:
            build_room(mb, room, rng)
        for p in spec.props:
            build_prop(mb, p)
        self.lamps, flicker = build_lamps(mb, spec, catalogue, rng, n_frames)
        groups = mb.groups(R_LEVELS, G_LEVELS)
        self.n_triangles = sum(len(v) for v in groups.values()) // 3
        self.scene = pyrender.Scene(bg_color=[0, 0, 0, 0], ambient_light=[0, 0, 0])

        def material(rq, gq):
            return pyrender.MetallicRoughnessMaterial(
                baseColorFactor=[rq / (R_LEVELS - 1), gq / (G_LEVELS - 1), 0.0, 1.0], doubleSided=True)
        self.scene.add(pyrender.Mesh([pyrender.Primitive(positions=P, material=material(rq, gq), mode=4)
                                      for (rq, gq), P in groups.items()]))
        self.flicker = []      # (material, lamp index, R, nominal G)
        for tris, g, li in flicker:
            fb = MeshBuilder()
            fb.add(tris, 0.9, g, shaded=False)
            prims = []
            for (rq, gq), P in fb.groups(R_LEVELS, G_LEVELS).items():
                m = material(rq, gq)
                prims.append(pyrender.Primitive(positions=P, material=m, mode=4))
                self.flicker.append((m, li, rq / (R_LEVELS - 1), gq / (G_LEVELS - 1)))
            self.scene.add(pyrender.Mesh(prims))
        # render canvas: the pinhole camera with a margin (distortion is applied by remap)
        K = cam.K.copy()
        K[0, 2] += MARGIN_PX
        K[1, 2] += MARGIN_PX
        self.rcam = Camera(K=K, width=cam.width + 2 * MARGIN_PX, height=cam.height + 2 * MARGIN_PX)
        self.map_x, self.map_y = effects.distortion_maps(cam, K)
        Wr, Hr = self.rcam.width, self.rcam.height
        u, v = np.meshgrid(np.arange(Wr, dtype=np.float64), np.arange(Hr, dtype=np.float64))
        self.rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)  # z = 1
        # canvas pixels that land inside the output image after distortion
        uv, _ = cv2.projectPoints(self.rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.dist)
        uv = uv.reshape(Hr, Wr, 2)
        self.valid = (uv[..., 0] >= -0.5) & (uv[..., 0] < cam.width - 0.5) & \
                     (uv[..., 1] >= -0.5) & (uv[..., 1] < cam.height - 0.5)
        # the output image's area on the canvas (its border undistorted): the exact in-image
        # part of an emitter polygon (visibility)
        W, H = cam.width, cam.height
        t = np.linspace(0.0, 1.0, 129)[:-1]
        border = np.concatenate([np.c_[-0.5 + t * W, np.full_like(t, -0.5)],
                                 np.c_[np.full_like(t, W - 0.5), -0.5 + t * H],
                                 np.c_[W - 0.5 - t * W, np.full_like(t, H - 0.5)],
                                 np.c_[np.full_like(t, -0.5), H - 0.5 - t * H]])
        canvas = cv2.undistortPoints(border.reshape(-1, 1, 2), cam.K, cam.dist, P=K).reshape(-1, 2)
        self.image_poly = Polygon(canvas).buffer(0)
        self.vignette = effects.vignetting_map(cam.width, cam.height)
        self.ae = effects.AutoExposure(target=0.47 * spec.exposure_bias)
        self.nominal_corners = {m.id: m.emitter_corners for m in catalogue}

    # ------------------------------------------------------------------ per frame
    def _lamp_gain(self, li: int, frame_id: int) -> float:
        lamp = self.lamps[li]
        return 1.0 if lamp.flicker is None else float(lamp.flicker[min(frame_id, len(lamp.flicker) - 1)])

    def _reflections(self, T_W_C, depth, frame_id):
        """Radiance of lamps mirrored in glossy horizontal planes, only where the plane is seen."""
        out = None
        T_C_W = invert(T_W_C)
        c = T_W_C[:3, 3]
        Hr, Wr = depth.shape
        K = self.rcam.K
        for gp in self.spec.glossy:
            if c[2] <= gp.z + 0.05:
                continue
            buf, box = None, None
            for li, lamp in enumerate(self.lamps):
                E = lamp.emitter_W.copy()
                if E[:, 2].mean() <= gp.z:
                    continue
                E[:, 2] = 2 * gp.z - E[:, 2]
                cen = E.mean(0)
                pc = transform_points(T_C_W, E)
                if np.any(pc[:, 2] < 0.1):
                    continue
                uv = pc[:, :2] / pc[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
                if uv[:, 0].max() < 0 or uv[:, 0].min() >= Wr or uv[:, 1].max() < 0 or uv[:, 1].min() >= Hr:
                    continue
                # the line of sight to the mirrored lamp must cross the plane inside its extent
                s = (c[2] - gp.z) / max(c[2] - cen[2], 1e-6)
                hit = c + s * (cen - c)
                if not (gp.x0 - 0.3 <= hit[0] <= gp.x1 + 0.3 and gp.y0 - 0.3 <= hit[1] <= gp.y1 + 0.3):
                    continue
                if buf is None:
                    buf = np.zeros((Hr, Wr), np.float32)
                val = lamp.intensity * self._lamp_gain(li, frame_id) * E_MAX * gp.reflectance
                cv2.fillPoly(buf, [np.round(uv * 16).astype(np.int32)], float(val), lineType=cv2.LINE_AA, shift=4)
                b = np.r_[uv.min(0), uv.max(0)]
                box = b if box is None else np.r_[np.minimum(box[:2], b[:2]), np.maximum(box[2:], b[2:])]
            if buf is None:
                continue
            pad = int(3 * gp.roughness_px) + 2
            x0, y0 = int(max(box[0] - pad, 0)), int(max(box[1] - pad, 0))
            x1, y1 = int(min(box[2] + pad + 1, Wr)), int(min(box[3] + pad + 1, Hr))
            if x1 <= x0 or y1 <= y0:
                continue
            sub = cv2.GaussianBlur(buf[y0:y1, x0:x1], (0, 0), gp.roughness_px)
            rays = self.rays[y0:y1, x0:x1]
            dz = rays @ T_W_C[2, :3]
            with np.errstate(divide="ignore", invalid="ignore"):
                zp = (gp.z - c[2]) / dz
            d = depth[y0:y1, x0:x1]
            hitx = c[0] + zp * (rays @ T_W_C[0, :3])
            hity = c[1] + zp * (rays @ T_W_C[1, :3])
            on = (zp > 0) & (np.abs(d - zp) < 0.01 + 0.003 * zp) & \
                 (hitx >= gp.x0) & (hitx <= gp.x1) & (hity >= gp.y0) & (hity <= gp.y1)
            if out is None:
                out = np.zeros((Hr, Wr), np.float32)
            out[y0:y1, x0:x1] += np.where(on, sub, 0.0)
        return out

    def visibility(self, frame_id: int, T_W_C: np.ndarray, depth: np.ndarray) -> list[dict]:
        """Ground-truth rows (CONTRACTS §5 visibility.csv) of one frame; ``depth``: the render
        canvas's depth sampled at the pixel centres (``lampflow.render.render(depth_only=True)``)."""
        rows = []
        T_C_W = invert(T_W_C)
        K = self.rcam.K
        Hr, Wr = depth.shape
        cpos = T_W_C[:3, 3]
        for li, lamp in enumerate(self.lamps):
            # the lit polygon: the emitter as rendered (recessed behind louvres for model_4)
            pc = transform_points(T_C_W, lamp.extra.get("lit_W", lamp.emitter_W))
            if np.any(pc[:, 2] < 0.05):
                continue
            T_C_O = T_C_W @ lamp.T_W_O
            n_C = T_C_O[:3, 2]
            p0 = pc.mean(0)             # a point of the lit plane
            uv = pc[:, :2] / pc[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
            x, y = uv[:, 0], uv[:, 1]
            area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
            if x.max() < 0 or x.min() >= Wr or y.max() < 0 or y.min() >= Hr or area < 0.5:
                continue
            x0, y0 = max(int(np.floor(x.min())), 0), max(int(np.floor(y.min())), 0)
            x1, y1 = min(int(np.ceil(x.max())) + 1, Wr), min(int(np.ceil(y.max())) + 1, Hr)
            # the polygon's pixels: those whose centre it contains (their count estimates its
            # area without bias; cv2.fillPoly's also take the pixels its edges cross, which
            # over-counts thin polygons and looks past their edges at the bezel)
            P = Polygon(uv).buffer(0)
            gx, gy = np.meshgrid(np.arange(x0, x1, dtype=np.float64), np.arange(y0, y1, dtype=np.float64))
            mask = contains_xy(P, gx, gy)
            if not (mask & self.valid[y0:y1, x0:x1]).any():     # thinner than a pixel: its crossed pixels
                m8 = np.zeros((y1 - y0, x1 - x0), np.uint8)
                cv2.fillPoly(m8, [np.round((uv - [x0, y0]) * 16).astype(np.int32)], 1, shift=4)
                mask = m8.astype(bool)
            inview = mask & self.valid[y0:y1, x0:x1]
            if not inview.any():
                continue
            if float(n_C @ p0) < 0:     # the emitting side faces the camera
                rays = self.rays[y0:y1, x0:x1]
                with np.errstate(divide="ignore", invalid="ignore"):
                    zplane = float(n_C @ p0) / (rays @ n_C)
                # the depth buffer's resolution (24 bit, znear 0.1 m: z²·6e-7) with a wide margin;
                # and no more: a luminaire's own blades and bezel, millimetres in front of its lit
                # surface, must hide it
                tol = 0.001 + 2e-5 * zplane ** 2
                d = depth[y0:y1, x0:x1]
                seen = inview & (d > 0) & (d >= zplane - tol)
                # in-image part exact on the polygon; the occluded share from the pixels
                inside = float(P.intersection(self.image_poly).area / P.area) if P.area > 0 else 0.0
                vis = min(1.0, inside * float(seen.sum()) / float(inview.sum()))
            else:
                vis = 0.0
            dvec = lamp.T_W_O[:3, 3] - cpos
            dist = float(np.linalg.norm(dvec))
            elev = float(np.degrees(np.arcsin(np.clip(dvec[2] / max(dist, 1e-9), -1, 1))))
            px = self.cam.project(T_C_O, self.nominal_corners[lamp.model_id])
            rows.append({"frame_id": frame_id, "lamp_id": lamp.lamp_id, "visible_fraction": round(vis, 4),
                         "gain": round(self._lamp_gain(li, frame_id), 4),
                         "distance_m": round(dist, 4), "elevation_deg": round(elev, 3),
                         "emitter_px": json.dumps([[round(float(a), 2), round(float(b), 2)] for a, b in px])})
        return rows

    def render(self, frame_id: int, T_W_C: np.ndarray, flow_px: np.ndarray, dt: float, rng):
        """(frame uint8 (H,W), visibility rows, auto-exposure gain) of one frame."""
        pyrender = shared_render.pyrender
        for m, li, r, g in self.flicker:
            m.baseColorFactor = np.array([r, g * self._lamp_gain(li, frame_id), 0.0, 1.0])
        color, depth = shared_render.render(self.scene, self.rcam, T_W_C, flags=pyrender.RenderFlags.FLAT,
                                            znear=0.1, zfar=80.0)
        col = color.astype(np.float32) * (1.0 / 255.0)
        rad = col[..., 0] + col[..., 1] * E_MAX
        refl = self._reflections(T_W_C, depth, frame_id)
        if refl is not None:
            rad = rad + refl
        img = cv2.remap(rad, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        img = effects.motion_blur(img, flow_px)
        gain = self.ae.update(img, dt)
        img = effects.bloom(img * gain)
        img = img * self.vignette
        frame = effects.sensor(img, rng)
        # the ground truth needs depth at the pixel centres: the colour pass's depth is one
        # multisample's, ≈ 0.4 px off (lampflow.render), which on an oblique emitter is
        # several mm (the blades of a louvre in front of the reflector would count as seen)
        _, depth_c = shared_render.render(self.scene, self.rcam, T_W_C, depth_only=True, znear=0.1, zfar=80.0)
        return frame, self.visibility(frame_id, T_W_C, depth_c), gain
