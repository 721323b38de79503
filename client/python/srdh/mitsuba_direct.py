"""srdh_direct's methods (srdh.mitsuba.integrator): a direct-lighting integrator whose shadow
rays srdh answers. The Mitsuba class is made from SrdhDirectBase and mi.SamplingIntegrator
when the variant is known (srdh.mitsuba._integrator_class)."""

import os
import time

import numpy as np

from .client import Client
from .mitsuba import (_check_mode, _host_variant, _mis, _modules, _ray_test_embedded, _service_answers, attached_tracer,
                      default_threads, local_tracer, pack_rays, srdh_transport, unpack_answers, upload)


class SrdhDirectBase:  # its methods, copied onto a subclass of mi.SamplingIntegrator
    """Direct lighting: emitters seen directly, plus `emitter_samples` emitter samples per
    hit (and `bsdf_samples` BSDF samples, with MIS, if asked), every emitter sample's shadow
    ray answered by srdh-server in one batch per sample pass.

    Properties: mode ("embedded": the scene's srdh.LocalTracer in this process, made at
    its first render and kept; "service": srdh-server; "attached": the scene's
    srdh.AttachedTracer on the server's trees (its triangles uploaded unless scene_id is
    given), made at its first render and kept; default "attached" when a server, scene_id or
    client is given, or $SRDH_SERVER is set ("service" with a transport or a GPU variant),
    else "embedded"),
    server (host:port; default $SRDH_SERVER), scene_id (default: the scene is uploaded at
    its first render), emitter_samples (1), bsdf_samples (0), hide_emitters (false),
    visibility ("srdh", or "mitsuba": scene.ray_test on the same rays, a baseline),
    precision ("default", "fast", "robust"), tree ("auto"), batch_rays (1048576);
    embedded and attached: threads (0: every core), learn (true; attached: the traffic
    sampled for the server), sample_passes (true; false: the passes teach the tracer
    nothing, its tree stays as it is).
    Attributes: client (a srdh.Client, made from `server` if not set), transport (see
    ray_test), tracer (embedded, attached: a srdh.LocalTracer or srdh.AttachedTracer to use
    instead of the scene's),
    on_shadow_rays (a callable given each batch's packed rays, lanes and answers)."""

    def __init__(self, props):
        _modules()[0].SamplingIntegrator.__init__(self, props)  # the class is made on Mitsuba's (copied methods: no zero-argument super())
        self.server = props.get("server", "") or None
        self.scene_id = props.get("scene_id", "") or None
        self.emitter_samples = int(props.get("emitter_samples", 1))
        self.bsdf_samples = int(props.get("bsdf_samples", 0))
        self.hide_emitters = bool(props.get("hide_emitters", False))
        self.visibility = props.get("visibility", "srdh")
        self.precision = props.get("precision", "default")
        self.batch_rays = int(props.get("batch_rays", 1 << 20))
        self.mode = props.get("mode", "") or None
        self.tree = props.get("tree", "auto")
        self.threads = int(props.get("threads", 0))
        self.learn = bool(props.get("learn", True))
        self.sample_passes = bool(props.get("sample_passes", True))
        if self.mode is not None:
            _check_mode(self.mode)
        if self.visibility not in ("srdh", "mitsuba"):
            raise ValueError(f"srdh_direct: visibility must be 'srdh' or 'mitsuba', not {self.visibility!r}")
        if self.emitter_samples < 0 or self.bsdf_samples < 0 or self.emitter_samples + self.bsdf_samples == 0:
            raise ValueError("srdh_direct: emitter_samples and bsdf_samples must be >= 0 and not both 0")
        self.client = None
        self.transport = None
        self.tracer = None
        self.timings = None  # a dict: gains "rays" (the shadow rays' kernel) and ray_test's seconds
        self.on_shadow_rays = None
        self._uploaded = {}  # id(scene) -> (scene, scene id)
        self.shadow_rays = 0

    def _scene_id(self, scene):
        if self.scene_id:
            return self.scene_id
        got = self._uploaded.get(id(scene))
        if got is None or got[0] is not scene:
            got = (scene, upload(self._client(), scene, precision=self.precision))
            self._uploaded[id(scene)] = got
        return got[1]

    def _client(self):
        if self.client is None:
            self.client = Client(self.server)
        return self.client

    def chosen_mode(self):
        """mode, or the default: attached when a server is named (the engine in this process
        on the server's trees: no server work per pass), service when a
        transport is named (a service option) or the variant is not a CPU one, else embedded."""
        if self.mode:
            return self.mode
        if self.transport:
            return "service"
        named = self.client or self.server or self.scene_id or os.environ.get("SRDH_SERVER")
        if named and not _host_variant():
            return "service"  # a GPU variant's rays are not in host memory
        return "attached" if named else "embedded"

    def _tracer(self, scene):
        if self.tracer is not None:
            return self.tracer
        precision = "fast" if self.precision == "default" else self.precision
        if self.chosen_mode() == "attached":
            return attached_tracer(scene, self._client(), self._scene_id(scene), threads=self.threads or default_threads(),
                                   precision=precision, learn=self.learn)
        return local_tracer(scene, threads=self.threads or default_threads(), precision=precision, learn=self.learn)

    def occluded(self, scene, rays, active):
        """The shadow rays' answers from the chosen source; `on_shadow_rays` sees them."""
        mi, dr = _modules()
        n = dr.width(active)
        if self.visibility == "mitsuba" and self.on_shadow_rays is None:
            return scene.ray_test(rays, active)
        if self.visibility == "srdh" and self.chosen_mode() in ("embedded", "attached"):
            # The columns are read where Dr.Jit holds them, the mask passed, nothing compacted.
            tracer = self._tracer(scene)
            before = tracer.stats()["rays_answered"]
            out = _ray_test_embedded(scene, rays, active, tracer=tracer, tree=self.tree, sample=self.sample_passes,
                                     timings=self.timings)
            self.shadow_rays += tracer.stats()["rays_answered"] - before  # the lanes traced
            if self.on_shadow_rays is not None:
                lanes, packed = pack_rays(rays, active)
                answers = dr.gather(mi.Bool, out, lanes).numpy() if len(packed) else np.zeros(0, bool)
                self.on_shadow_rays(packed, lanes.numpy(), answers)
            return out
        _check_mode(self.chosen_mode())
        if self.visibility == "srdh" and self.on_shadow_rays is None:
            # ray_test's service pass: on a CPU variant the columns packed natively into the
            # region or the request; a transport callable or a GPU variant's rays by Dr.Jit.
            out, sent = _service_answers(self._client(), self._scene_id(scene), rays, active, self.transport, self.timings,
                                         batch_rays=self.batch_rays, precision=self.precision, tree=self.tree)
            self.shadow_rays += sent
            return out
        lanes, packed = pack_rays(rays, active)
        if self.visibility == "mitsuba":
            occ = scene.ray_test(rays, active)
            answers = dr.gather(mi.Bool, occ, lanes).numpy() if len(packed) else np.zeros(0, bool)
            out = occ
        else:
            send = self.transport if callable(self.transport) else srdh_transport(
                self._client(), self._scene_id(scene), batch_rays=self.batch_rays, precision=self.precision, tree=self.tree,
                transport=self.transport)
            answers = send(packed) if len(packed) else np.zeros(0, bool)
            out = unpack_answers(lanes, answers, n)
        self.shadow_rays += len(packed)
        if self.on_shadow_rays is not None:
            self.on_shadow_rays(packed, lanes.numpy(), np.asarray(answers, dtype=bool))
        return out

    def sample(self, scene, sampler, ray, medium=None, active=True):
        mi, dr = _modules()
        active = mi.Bool(active)
        si = scene.ray_intersect(ray, active)
        result = mi.Spectrum(0.0)
        if not self.hide_emitters:
            result += si.emitter(scene, active).eval(si, active)
        bsdf = si.bsdf(ray)
        ctx = mi.BSDFContext()
        smooth = active & si.is_valid() & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
        ne, nb = self.emitter_samples, self.bsdf_samples
        frac_e, frac_b = ne / (ne + nb), nb / (ne + nb)
        for _ in range(ne):
            ds, emitter_weight = scene.sample_emitter_direction(si, sampler.next_2d(smooth), False, smooth)
            act = smooth & (ds.pdf != 0)
            shadow = si.spawn_ray_to(ds.p)
            wo = si.to_local(ds.d)
            bsdf_val, bsdf_pdf = bsdf.eval_pdf(ctx, si, wo, act)
            weight = dr.select(ds.delta, 1.0, _mis(ds.pdf * frac_e, bsdf_pdf * frac_b)) if nb else 1.0
            contribution = bsdf_val * emitter_weight * weight / ne
            # The rays and what they would add are evaluated before the visibility, on
            # either source, so that both renders run the same kernels.
            t0 = time.perf_counter() if self.timings is not None else 0
            dr.eval(shadow, contribution, act)
            if self.timings is not None:
                dr.sync_thread()  # profiling only: the kernel's own time
                self.timings["rays"] = self.timings.get("rays", 0.0) + time.perf_counter() - t0
            occluded = self.occluded(scene, shadow, act)
            result += dr.select(act & ~occluded, contribution, 0.0)
        for _ in range(nb):
            # A BSDF sample reaches an emitter by a closest hit (Mitsuba's), not a shadow ray.
            bs, bsdf_weight = bsdf.sample(ctx, si, sampler.next_1d(smooth), sampler.next_2d(smooth), smooth)
            ray_b = si.spawn_ray(si.to_world(bs.wo))
            si_b = scene.ray_intersect(ray_b, smooth)
            emitter = si_b.emitter(scene, smooth)
            hit = smooth & (emitter != None)  # noqa: E711 - Dr.Jit compares pointer arrays so
            value = emitter.eval(si_b, hit)
            delta = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
            ds = mi.DirectionSample3f(scene, si_b, si)
            emitter_pdf = dr.select(delta, 0.0, scene.pdf_emitter_direction(si, ds, hit & ~delta))
            weight = _mis(bs.pdf * frac_b, emitter_pdf * frac_e) if ne else 1.0
            result += dr.select(hit, bsdf_weight * value * weight / nb, 0.0)
        return result, si.is_valid() | ~active, []

    def to_string(self):
        return (f"SrdhDirect[mode={self.chosen_mode()}, visibility={self.visibility}, emitter_samples={self.emitter_samples}, "
                f"bsdf_samples={self.bsdf_samples}]")
