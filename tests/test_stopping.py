"""Only the rays the error needs (core/stopping.py, bake/early_stop.py; issue 17):
the strided rounds, the quality of their subsets, the threshold's closed form, a
vertex that goes to the budget is the fixed bake's bit for bit, a bake in shares
is the one-process bake, and the early stop keeps the error under other worlds."""
import numpy as np
import pytest

from blender_helpers import module, suzanne_scene
from test_core_transfer import ref_halfspace

from core import sampling, stopping, transfer
from core.sh import eval_sh


def test_rounds_partition_the_set_into_strided_subsets():
    plan = stopping.rounds(256, 64)
    assert [s for s, _ in plan] == [4, 2, 1]
    assert [len(new) for _, new in plan] == [64, 64, 128]
    seen = np.concatenate([new for _, new in plan])
    assert np.array_equal(np.sort(seen), np.arange(256))
    for s, new in plan:                       # each round completes the set of its stride
        assert set(np.arange(0, 256, s)) <= set(seen[:np.flatnonzero(np.isin(seen, new))[-1] + 1])
    assert [s for s, _ in stopping.rounds(100, 32)] == [2, 1]
    assert [s for s, _ in stopping.rounds(48, 32)] == [1]
    assert stopping.first_round(256, 32) == 64 and stopping.first_round(64, 32) == 32


def _halfspace_error(sets, seeds=4, k=80):
    """RMS transfer error (relative) of direction sets on random normals, each under
    its own half-space occluder w.z < h: sets(unit, seeds) -> (K, R, 3). The
    estimator is core.transfer's on exactly these directions."""
    rng = np.random.default_rng(7)
    unit, _ = sampling.normalize_normals(rng.normal(size=(k, 3)))
    h = rng.uniform(-0.7, 0.7, k)
    ref = np.array([ref_halfspace(unit[i], h[i], 5) for i in range(k)])
    tu = transfer.unshadowed_transfer(unit, 5)
    errs = []
    for sd in range(seeds):
        d = np.asarray(sets(unit, sampling.vertex_seeds(sd, np.arange(k))))
        r = d.shape[1]
        vis = d[..., 2] >= h[:, None]
        y = eval_sh(d.reshape(-1, 3), 5).reshape(k, r, -1)
        v = vis.mean(axis=1)
        est = v[:, None] * tu + np.pi / r * ((y * vis[..., None]).sum(axis=1) - v[:, None] * y.sum(axis=1))
        errs.append(np.mean((est - ref) ** 2))
    return float(np.sqrt(np.mean(errs) / np.mean(ref ** 2)))


@pytest.mark.parametrize("n, stride", [(256, 2), (256, 4), (256, 8), (1024, 16)])
def test_prefix_quality_table_is_conservative(n, stride):
    m = n // stride
    fresh = _halfspace_error(lambda u, s: sampling.directions_batch("low_discrepancy", m, 0, m, u, s))
    subset = _halfspace_error(lambda u, s: sampling.directions_at(
        "low_discrepancy", n, np.arange(0, n, stride), u, s))
    # 80 normals x 4 seeds: the ratio is known to about 15%.
    assert subset / fresh <= stopping.PREFIX_QUALITY[stride] * 1.15, (subset, fresh)


def test_threshold_closed_form():
    order, H = 2, 4
    energy = np.array([2.0, 1.0, 0.5, 0.25])
    flat = np.ones(8)                       # P_l = 1 for every band
    steep = np.array([1.0, 0.5, 0.01, 0.001, 0, 0, 0, 0])
    tau, detail = stopping.threshold(energy, order, {"flat": flat, "steep": steep}, kappa=0.5)
    per = lambda p: p[:H] / (2 * np.arange(H) + 1) * energy / np.pi ** 2    # noqa: E731
    want = {k: 0.25 * 4 * np.pi * per(p)[order:].sum() / p[:order].sum() for k, p in
            (("flat", flat), ("steep", steep))}
    assert tau == pytest.approx(min(want.values()))
    assert detail["binding"] == "steep"
    assert detail["truncation"] == pytest.approx(np.sqrt(per(steep)[2:].sum() / per(steep)[:2].sum()))
    # A world without truncation (nothing beyond the order) stops nothing.
    assert stopping.threshold(energy, order, {"const": [1, 0, 0, 0]})[0] == 0.0


def test_budget_bound_holds_under_every_world():
    """The budget bound's safety (core.stopping): against the exact half-space
    transfer, under worlds of very different spectra (flat, smooth, steep, a sun),
    the fixed bake's half-shadowed vertices are at most as noisy as the closed form
    c(B)^2 (1/4) / (B - 1) |L|^2 / (4 pi) says (within 25%), and the vertices the
    bound stops are on average at most BUDGET_FACTOR times that."""
    rng = np.random.default_rng(11)
    k, budget = 240, 256
    unit, _ = sampling.normalize_normals(rng.normal(size=(k, 3)))
    h = np.concatenate([rng.uniform(-0.95, 0.95, k - 80), rng.uniform(-1, -0.9, 40), rng.uniform(0.9, 1, 40)])
    ref = np.array([ref_halfspace(unit[i], h[i], 5) for i in range(k)])
    tau = stopping.budget_threshold(budget)
    assert tau == pytest.approx(stopping.BUDGET_FACTOR * stopping.budget_threshold(budget, 1.0))
    runs = {"fixed": [], "early": []}
    for seed in range(3):
        for kind, t in (("fixed", 0.0), ("early", tau)):
            runs[kind].append(stopping.nested_transfer(unit, 5, budget, _occluder(h), np.arange(k), seed, t,
                                                       None, first=64))
    stopped = np.stack([r.rays for r in runs["early"]]) < budget
    assert 0.3 < stopped.mean() < 0.95, stopped.mean()
    v = ref[:, 0] / (np.pi * 0.5 / np.sqrt(np.pi))
    half = (v > 0.35) & (v < 0.65)
    sun = np.zeros((25, 3))
    sun[:, 0] = 50.0 * sh_eval_one(np.array([0.3, -0.5, 0.8]))
    worlds = {"flat": rng.normal(size=(25, 3)), "sun": sun + 0.1}
    for name, decay in (("smooth", 1.5), ("steep", 3.0)):
        worlds[name] = rng.normal(size=(25, 3)) * np.repeat(np.arange(5) + 1.0, 2 * np.arange(5) + 1)[:, None] ** -decay
    for name, lig in worlds.items():
        sq = {kind: np.stack([(((r.transfer - ref) @ lig / np.pi) ** 2).sum(axis=1) for r in rs])
              for kind, rs in runs.items()}
        # The closed form (every channel together): what the full budget leaves at v = 1/2.
        closed = stopping.budget_threshold(budget, 1.0) * (lig ** 2).sum() / (4 * np.pi)
        worst = sq["fixed"][:, half].mean() / closed
        got = sq["early"][stopped].mean() / closed
        print(f"\n{name}: fixed half-shadowed {worst:.2f}, stopped {got:.2f} (x the closed form)")
        assert worst <= 1.25, (name, worst)
        assert got <= stopping.BUDGET_FACTOR, (name, got)


def sh_eval_one(d):
    return eval_sh(np.asarray(d, float)[None] / np.linalg.norm(d), 5)[0]


def _occluder(h):
    return lambda rows: (lambda dirs: np.asarray(dirs)[..., 2] < h[rows, None])


def test_budget_vertices_are_the_fixed_bake_bit_for_bit():
    from core import adaptive
    rng = np.random.default_rng(3)
    k = 60
    normals = rng.normal(size=(k, 3))
    h = rng.uniform(-0.9, 0.9, k)
    lighting = rng.normal(size=(25, 3))
    ids = np.arange(k) + 1000
    plain = adaptive.adaptive_transfer(normals, 5, 256, _occluder(h), ids, 9, lighting, 0.0)
    none = stopping.nested_transfer(normals, 5, 256, _occluder(h), ids, 9, 0.0, lighting, first=64)
    assert np.array_equal(none.transfer, plain.transfer) and np.array_equal(none.noise, plain.noise)
    assert np.array_equal(none.rays, plain.rays)
    # A large tau stops every vertex after its first round: the strided subset's own estimate.
    every = stopping.nested_transfer(normals, 5, 256, _occluder(h), ids, 9, 1.0, lighting, first=64)
    assert (every.rays == 64).all()
    unit, _ = sampling.normalize_normals(normals)
    seeds = sampling.vertex_seeds(9, ids)
    sub = transfer.shadowed_transfer(normals, 5, 256, None, seeds, lighting, indices=np.arange(0, 256, 4),
                                     known=sampling.directions_at("low_discrepancy", 256, np.arange(0, 256, 4),
                                                                  unit, seeds)[..., 2] < h[:, None])
    np.testing.assert_allclose(every.transfer, sub.transfer, rtol=1e-12, atol=1e-12)
    # In between, each vertex is one of the two.
    mid = stopping.nested_transfer(normals, 5, 256, _occluder(h), ids, 9, 2e-4, lighting, first=64)
    assert set(np.unique(mid.rays)) <= {64, 128, 256} and len(np.unique(mid.rays)) > 1


@pytest.fixture
def scene(ext):
    return suzanne_scene(ext, grid=16)


@pytest.fixture
def always(ext, monkeypatch):
    """The early stop whatever saving the pilot predicts (its rule, not its gate)."""
    monkeypatch.setattr(module(ext, "early_stop"), "MIN_SAVING", 0.0)


def test_the_gate_casts_every_ray_where_the_saving_is_small(ext, scene, monkeypatch):
    """Where the pilot predicts less than MIN_SAVING (raised here above what this
    scene saves: at order 5 the budget bound saves 7-52% on such objects), every ray
    is cast: the fixed bake, bit for bit."""
    J, S, E = module(ext, "job"), module(ext, "settings"), module(ext, "early_stop")
    monkeypatch.setattr(E, "MIN_SAVING", 0.95)
    context, objs = scene
    out = {}
    for early in (True, False):
        job = J.BakeJob(context, objs, S.BakeSettings(order=5, suns='OFF', skip_unchanged=False,
                                                      early_stop=early))
        rep = job.run()
        out[early] = (np.concatenate([job.results[o.name].transfer for o in objs]), rep)
    stops = [o["early_stop"] for o in out[True][1]["objects"]]
    assert all(not s["used"] and 0.0 < s["predicted_saving"] < 0.95 and "every ray" in s["reason"] for s in stops)
    assert np.array_equal(out[True][0], out[False][0])       # the fixed bake, bit for bit


def test_the_shipped_gate_opens_and_its_saving_is_achieved(ext, scene):
    """The gate as shipped (MIN_SAVING, not forced open): at order 3 with 256 rays the
    pilot predicts more than MIN_SAVING fewer rays, the early stop runs, and the
    saving the bake achieves (rays cast against the fixed bake's, the pilot's own
    rays apart and then counted in) is the predicted one within 0.1 (measured per
    object: predicted 0.54 and 0.61, achieved 0.57 and 0.55; with both objects in one
    batch: predicted 0.602, achieved 0.549 and 0.708, over the batch about 0.61)."""
    J, S, E = module(ext, "job"), module(ext, "settings"), module(ext, "early_stop")
    context, objs = scene
    assert E.MIN_SAVING == 0.4
    reps = {early: J.BakeJob(context, objs, S.BakeSettings(order=3, rays=256, suns='OFF', skip_unchanged=False,
                                                          early_stop=early)).run()
            for early in (True, False)}
    got, fixed = reps[True]["objects"], reps[False]["objects"]
    stops = [g["early_stop"] for g in got]
    for g, stop in zip(got, stops):
        assert stop["used"] and stop["predicted_saving"] > E.MIN_SAVING, (g["name"], stop)
    # Small objects share one pilot (bake/batches.py), so its prediction is the
    # batch's: compare it with the saving over the batch (here both objects).
    if all(stop.get("batch_objects", 1) == len(got) for stop in stops):
        groups = [list(range(len(got)))]
    else:
        assert all(stop.get("batch_objects", 1) == 1 for stop in stops), stops
        groups = [[i] for i in range(len(got))]
    for group in groups:
        cast = sum(got[i]["rays_cast"] for i in group)
        full = sum(fixed[i]["rays_cast"] for i in group)
        predicted = stops[group[0]]["predicted_saving"]
        achieved = 1.0 - cast / full
        names = [got[i]["name"] for i in group]
        print(f"\n{names}: predicted {predicted:.3f}, achieved {achieved:.3f}")
        assert abs(achieved - predicted) < 0.1, (names, achieved, stops)
        assert cast + sum(stops[i]["pilot_rays"] for i in group) < full


def test_shares_give_the_one_process_bake(ext, scene, always):
    J, S = module(ext, "job"), module(ext, "settings")
    context, objs = scene
    settings = S.BakeSettings(order=3, rays=128, suns='OFF', skip_unchanged=False)
    full = J.BakeJob(context, objs, settings)
    for _ in full.steps():
        pass
    assert any(full.results[o.name].report["leave_out"]["vertices_stopped_early"] for o in objs)
    for i in range(3):
        share = J.BakeJob(context, objs, settings, share=(i, 3))
        for _ in share.steps():
            pass
        for o in objs:
            r = share.results[o.name]
            # a share holds the float64 transfer (its part file's), the job what it
            # stores (float32, bake/held.py): the same values, bit for bit
            assert np.array_equal(r.transfer.astype(np.float32), full.results[o.name].transfer[r.share.ids])
            same = {k: v for k, v in r.report["early_stop"].items() if k != "seconds"}
            assert same == {k: v for k, v in full.results[o.name].report["early_stop"].items()
                            if k != "seconds"}


def test_early_stop_keeps_the_error_under_other_worlds(ext, scene, always):
    """Against a dense reference, under worlds other than the bake's: the early stop
    casts fewer rays, and its stopped vertices are on average about as noisy as the
    budget bound lets them be (BUDGET_FACTOR times the fixed bake's half-shadowed
    vertices, core.stopping, with the real shadows' margin), whatever the world."""
    import bpy
    J, S, W = module(ext, "job"), module(ext, "settings"), module(ext, "world")
    demo = module(ext, "demo_scene")
    context, objs = scene

    def transfers(**kw):
        job = J.BakeJob(context, objs, S.BakeSettings(order=5, suns='OFF', skip_unchanged=False, **kw))
        rep = job.run()
        return np.concatenate([job.results[o.name].transfer for o in objs]), \
            sum(o["rays_cast"] for o in rep["objects"]), rep

    ref, _, _ = transfers(rays=2048, early_stop=False, seed=5)
    fixed, cast_fixed, _ = transfers(rays=256, early_stop=False)
    early, cast_early, rep = transfers(rays=256)
    assert cast_early < cast_fixed
    assert all("early_stop" in o and o["early_stop"]["tau"] > 0 for o in rep["objects"])
    # The vertices the early stop changed (it stopped them), and the fixed bake's
    # noisiest ones (visible fraction about 1/2: the budget bound's unit).
    stopped = np.any(early != fixed, axis=1)
    v = ref[:, 0] / (np.pi * 0.5 / np.sqrt(np.pi))
    half = (v > 0.35) & (v < 0.65)
    assert stopped.sum() > 0.1 * len(v) and half.sum() > 50, (stopped.sum(), half.sum())
    for name in ("sunset", "studio", "city"):
        demo.make_world(bpy.context.scene, demo.bundled_hdri(name), rotation=(0.3, 0.0, 1.1))
        lig = W.world_lighting(bpy.context.scene, 5, dering='NONE')[0]
        r = ref @ lig
        sq = {k: np.mean((t @ lig - r) ** 2, axis=1) for k, t in (("fixed", fixed), ("early", early))}
        worst = sq["fixed"][half].mean()
        # (relit T . L here, not (T . L) / pi: pi^2 times core.stopping's closed form)
        closed = np.pi ** 2 * stopping.budget_threshold(256, 1.0) * (lig ** 2).sum() / 3 / (4 * np.pi)
        got = sq["early"][stopped].mean()
        err = {k: np.sqrt(np.mean(e) / np.mean(r ** 2)) for k, e in sq.items()}
        print(f"\n{name}: stopped {stopped.mean():.0%} of the vertices, their mean square noise "
              f"{got / worst:.2f}x the fixed bake's half-shadowed ones', {got / closed:.2f}x the closed form "
              f"(those {worst / closed:.2f}x); error {err['fixed']:.4f} -> {err['early']:.4f}")
        # The bound is the model's (core.stopping: c(R) and PREFIX_QUALITY measured on
        # half-space shadows); real shadows are rougher, so a stopped vertex's noise runs
        # up to about 1.3x over it (measured 1.5-2.6x at BUDGET_FACTOR 2, 1.0-3.4x at 4).
        bound = 1.5 * stopping.BUDGET_FACTOR * worst
        assert got <= bound, (name, got / worst, got / closed)
        # The whole object's noise: at most what the bound allows every stopped vertex.
        allowed = np.where(stopped, np.maximum(sq["fixed"], bound), sq["fixed"])
        assert np.mean(sq["early"]) <= np.mean(allowed), (name, err)
