import numpy as np

from datagen.body import makehuman as mh
from datagen.body.build import _TargetBank, morph
from datagen.body.phenotypes import Phenotype, age_weights, macro_target_weights, sample_adult


def test_macro_weights_follow_makehuman():
    # Default phenotype: only the average 'universal' target family, weights summing to 1 per family.
    w = macro_target_weights(Phenotype())
    assert sum(v for k, v in w.items() if k.startswith("universal")) == 1.0
    assert not any(k.startswith("height/") for k in w)
    a = age_weights(0.75)
    assert a == {"baby": 0.0, "child": 0.0, "young": 0.5, "old": 0.5}
    assert abs(sum(age_weights(0.3).values()) - 1) < 1e-9


def test_ten_components_explain_most_variance(body_model):
    total = float(body_model.explained_variance_ratio.sum())
    print(f"explained variance, 10 components: {total:.4f}")
    assert total > 0.99
    assert np.all(np.diff(body_model.explained_variance_ratio) <= 1e-12)


def test_heldout_reconstruction_error_mm(body_model, mpfb2):
    mesh, rig = mh.load_base_mesh(mpfb2), mh.load_rig(mpfb2)
    bank = _TargetBank(mpfb2)
    rng = np.random.default_rng(12345)  # not the build seed
    errs = []
    for _ in range(8):
        v = morph(mesh.vertices, bank, sample_adult(rng))
        v[:, 2] -= v[: mh.N_BODY, 2].min()
        h, t = mh.joints_from_vertices(rig, v)
        x = np.concatenate([v[: mh.N_BODY].ravel(), h.ravel(), t.ravel()])
        c = (x - body_model.mean) @ body_model.components.T
        rec = body_model.vertices(c)
        errs.append(np.linalg.norm(rec - v[: mh.N_BODY], axis=1).mean() * 1000)
    print(f"held-out mean vertex reconstruction error: {np.mean(errs):.2f} mm")
    assert np.mean(errs) < 8.0


def test_sampled_statures_and_joints(body_model):
    rng = np.random.default_rng(0)
    c = body_model.sample_coefficients(rng, 1000)
    assert np.all(np.abs(c) <= 1.5 * body_model.sigma + 1e-12)
    v = body_model.vertices(c)
    stature = v[..., 2].max(axis=1) - v[..., 2].min(axis=1)
    print(f"stature over 1000 samples: {stature.min():.3f} - {stature.max():.3f} m")
    assert 1.35 < stature.min() and stature.max() < 2.1
    heads, tails = body_model.bones(c)
    lo, hi = v.min(axis=1)[:, None], v.max(axis=1)[:, None]
    assert np.all((heads >= lo - 1e-6) & (heads <= hi + 1e-6))
    # the Head tail is MakeHuman's helper cube on the crown: up to ~1 cm above the skull
    assert np.all((tails >= lo - 1e-3) & (tails <= hi + 0.015))


def test_skin_weights_normalised(body_model):
    assert np.allclose(body_model.weights_val.sum(axis=1), 1.0)
    assert np.all(body_model.weights_val >= 0)


def test_tampered_body_model_is_refused(body_model_dir, tmp_path):
    import shutil

    import pytest

    from models.body.model import FILE, load_body_model
    from models.store.artifacts import ArtifactIntegrityError

    copy = tmp_path / "body_pca" / body_model_dir.name
    shutil.copytree(body_model_dir, copy)
    data = bytearray((copy / FILE).read_bytes())
    data[-100] ^= 0xFF
    (copy / FILE).write_bytes(bytes(data))
    with pytest.raises(ArtifactIntegrityError, match="sha256 mismatch"):
        load_body_model(copy)


def test_body_model_arrays_are_checked_naming_the_field(body_model_dir, tmp_path):
    """A body file whose card hash was rewritten with it: wrong shapes or indices are refused by field, not
    left to wrap round (a negative face index) or fail later as a KeyError."""
    import json
    import shutil

    import numpy as np
    import pytest

    from models.body.model import FILE, load_body_model
    from models.store.files import sha256_file, write_json_atomic

    with np.load(body_model_dir / FILE) as z:
        good = {k: z[k] for k in z.files}
    cases = {"faces": ("faces", lambda a: np.where(a == a.max(), -1, a)),
             "labels": ("labels", lambda a: a + 1),
             "weights_idx": ("weights_idx", lambda a: a[:, :0]),
             "components": ("components", lambda a: np.where(a == a.max(), np.nan, a)),
             "mean": ("mean", lambda a: a[:-3]),
             "roll": ("roll", None)}
    for i, (field, edit) in cases.items():
        copy = tmp_path / i / "body_pca" / body_model_dir.name
        shutil.copytree(body_model_dir, copy)
        arrays = dict(good)
        if edit is None:
            del arrays[field]
        else:
            arrays[field] = edit(arrays[field])
        np.savez(copy / FILE, **arrays)
        card = json.loads((copy / "card.json").read_text())
        write_json_atomic(copy / "card.json", {**card, "sha256": sha256_file(copy / FILE)})
        with pytest.raises(ValueError, match=rf"{FILE}: body model (lacks fields \['{field}'\]|field '{field}')"):
            load_body_model(copy)
