"""Checkpoints: resume files (.pt) and safetensors exports with a JSON card."""

import json

import pytest
import torch

from afnc_torch.checkpoints import (
    FORMAT_VERSION,
    CheckpointError,
    export_model,
    load_checkpoint,
    load_model,
    model_paths,
    read_checkpoint,
    read_model_card,
    save_checkpoint,
)
from afnc_torch.network.gfnn import GFNN


def make_model(u=3, r=4, s=2, dtype=torch.float64, seed=0, order=1, normalize=False):
    g = torch.Generator().manual_seed(seed)
    model = GFNN(r, s, order=order, normalize=normalize, dtype=dtype)
    model.set_input_range([-2.0] * r, [3.0] * r)
    p = model.num_terms
    model.add_rules(
        torch.randn(u, r, generator=g, dtype=dtype),
        torch.rand(u, r, generator=g, dtype=dtype) + 0.5,
        torch.randn(u, p, s, generator=g, dtype=dtype),
    )
    return model


def state(model):
    return {k: v.detach().clone() for k, v in model.state_dict().items() if isinstance(v, torch.Tensor)}


def assert_same_state(model, ref):
    now = state(model)
    assert now.keys() == ref.keys()
    for k in ref:
        torch.testing.assert_close(now[k], ref[k], rtol=0, atol=0)


# ---------------------------------------------------------------------------------------------- export
def test_export_load_round_trip_is_exact(tmp_path, dtype):
    model = make_model(dtype=dtype)
    st, card_path = export_model(tmp_path / "m", model, config={"a": 1}, data={"arms": 4},
                                 metrics={"rmse": [0.1, 0.2]})
    assert st.name == "m.safetensors" and card_path.name == "m.json"
    loaded, card = load_model(tmp_path / "m")
    assert loaded.centers.dtype == dtype
    assert_same_state(loaded, state(model))
    x = torch.randn(10, 4, dtype=dtype)
    torch.testing.assert_close(loaded(x), model(x), rtol=0, atol=0)
    assert card["num_rules"] == 3 and card["format_version"] == FORMAT_VERSION
    assert card["config"] == {"a": 1} and card["data"] == {"arms": 4}
    torch.testing.assert_close(torch.tensor(card["input_range"]["mins"], dtype=dtype),
                               torch.full((4,), -2.0, dtype=dtype))
    torch.testing.assert_close(torch.tensor(card["input_range"]["maxs"], dtype=dtype),
                               torch.full((4,), 3.0, dtype=dtype))
    # either suffix names the same model
    for name in ("m.json", "m.safetensors"):
        again, _ = load_model(tmp_path / name)
        assert_same_state(again, state(model))


@pytest.mark.parametrize("target_rules", [0, 1, 7])
def test_load_into_network_of_another_rule_count(tmp_path, target_rules):
    model = make_model(u=3)
    export_model(tmp_path / "m", model)
    target = make_model(u=target_rules, seed=5) if target_rules else GFNN(4, 2, dtype=torch.float64)
    weight = target.weight
    events = []
    target.register_resize_hook(lambda m, e: events.append(e.kind))
    load_model(tmp_path / "m", target)
    assert target.num_rules == 3 and target.weight is weight  # Parameter identity kept
    assert events == ["load"]
    assert_same_state(target, state(model))


def test_load_converts_dtype(tmp_path):
    model = make_model(dtype=torch.float64)
    export_model(tmp_path / "m", model)
    target = GFNN(4, 2, dtype=torch.float32)
    load_model(tmp_path / "m", target)
    torch.testing.assert_close(target.weight, model.weight.float(), rtol=0, atol=0)
    loaded, _ = load_model(tmp_path / "m", dtype=torch.float32)
    assert loaded.weight.dtype == torch.float32


def corruptions():
    def flip_byte(st, card):
        data = bytearray(st.read_bytes())
        data[-3] ^= 0xFF
        st.write_bytes(bytes(data))

    def truncate(st, card):
        st.write_bytes(st.read_bytes()[:-10])

    def truncate_card(st, card):
        card.write_text(card.read_text()[:40])

    def newer_version(st, card):
        c = json.loads(card.read_text())
        c["format_version"] = FORMAT_VERSION + 1
        card.write_text(json.dumps(c))

    def bad_version(st, card):
        c = json.loads(card.read_text())
        c["format_version"] = "one"
        card.write_text(json.dumps(c))

    def foreign_card(st, card):
        card.write_text(json.dumps({"format": "something-else"}))

    def card_lacks_hash(st, card):
        c = json.loads(card.read_text())
        del c["weights_sha256"]
        card.write_text(json.dumps(c))

    def card_lacks_model(st, card):
        c = json.loads(card.read_text())
        del c["model"]
        card.write_text(json.dumps(c))

    def wrong_rule_count_in_card(st, card):
        c = json.loads(card.read_text())
        c["num_rules"] = 5
        card.write_text(json.dumps(c))

    def rewrite(st, card, blob):
        """Replace the tensor file and make the card's hash and size agree with it."""
        import hashlib

        st.write_bytes(blob)
        c = json.loads(card.read_text())
        c["weights_sha256"], c["weights_bytes"] = hashlib.sha256(blob).hexdigest(), len(blob)
        card.write_text(json.dumps(c))

    def edit_tensors(st, card, fn):
        import safetensors.torch

        t = safetensors.torch.load(st.read_bytes())
        fn(t)
        rewrite(st, card, safetensors.torch.save(t))

    def garbage_with_matching_hash(st, card):
        rewrite(st, card, b"\x00" * 64)

    def extra_tensor(st, card):
        edit_tensors(st, card, lambda t: t.update(bogus=torch.zeros(1)))

    def negative_widths(st, card):
        edit_tensors(st, card, lambda t: t.update(widths=-t["widths"]))

    return [flip_byte, truncate, truncate_card, newer_version, bad_version, foreign_card, card_lacks_hash,
            card_lacks_model, wrong_rule_count_in_card, garbage_with_matching_hash, extra_tensor,
            negative_widths]


@pytest.mark.parametrize("corrupt", corruptions(), ids=lambda f: f.__name__)
def test_corrupt_export_rejected_and_target_unchanged(tmp_path, corrupt):
    export_model(tmp_path / "m", make_model(u=3))
    corrupt(*model_paths(tmp_path / "m"))
    target = make_model(u=2, seed=9)
    before = state(target)
    with pytest.raises(CheckpointError) as info:
        load_model(tmp_path / "m", target)
    assert str(tmp_path) in str(info.value)
    assert_same_state(target, before)
    assert target.num_rules == 2


def test_newer_version_message(tmp_path):
    export_model(tmp_path / "m", make_model())
    _, card = model_paths(tmp_path / "m")
    c = json.loads(card.read_text())
    c["format_version"] = 99
    card.write_text(json.dumps(c))
    with pytest.raises(CheckpointError, match="newer"):
        read_model_card(tmp_path / "m")


@pytest.mark.parametrize(
    "kwargs", [{"r": 3}, {"s": 1}, {"order": 0}, {"normalize": True}], ids=["r", "s", "order", "normalize"]
)
def test_mismatched_network_rejected(tmp_path, kwargs):
    export_model(tmp_path / "m", make_model())
    r, s = kwargs.get("r", 4), kwargs.get("s", 2)
    target = GFNN(r, s, order=kwargs.get("order", 1), normalize=kwargs.get("normalize", False),
                  dtype=torch.float64)
    before = state(target)
    with pytest.raises(CheckpointError, match="the network has"):
        load_model(tmp_path / "m", target)
    assert_same_state(target, before)


def test_missing_files(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_model(tmp_path / "nothing")
    st, _ = export_model(tmp_path / "m", make_model())
    st.unlink()
    with pytest.raises(FileNotFoundError):
        load_model(tmp_path / "m")
    with pytest.raises(FileNotFoundError):
        read_checkpoint(tmp_path / "nothing.pt")


def test_invalid_model_description(tmp_path):
    export_model(tmp_path / "m", make_model())
    _, card = model_paths(tmp_path / "m")
    c = json.loads(card.read_text())
    c["model"]["in_features"] = 0
    card.write_text(json.dumps(c))
    with pytest.raises(CheckpointError, match="invalid model description"):
        load_model(tmp_path / "m")


def test_export_rejects_bad_arguments(tmp_path):
    with pytest.raises(TypeError, match="GFNN"):
        export_model(tmp_path / "m", torch.nn.Linear(2, 2))
    with pytest.raises(TypeError, match="config"):
        export_model(tmp_path / "m", make_model(), config=42)
    with pytest.raises(TypeError):  # not JSON: nothing written
        export_model(tmp_path / "m", make_model(), metrics={"x": object()})
    assert not any(tmp_path.iterdir())


def _spy_temp_files(monkeypatch):
    """The temporary files the atomic writer creates (each path, as mkstemp made it)."""
    import tempfile

    from afnc_torch import jsonio

    made, mkstemp = [], tempfile.mkstemp

    def spy(*a, **kw):
        fd, path = mkstemp(*a, **kw)
        made.append(path)
        return fd, path

    monkeypatch.setattr(jsonio.tempfile, "mkstemp", spy)
    return made


def test_a_failed_write_leaves_nothing(tmp_path, monkeypatch):
    """A write that fails after its temporary file exists leaves neither that file nor a target: a
    resume file whose payload fails mid-serialisation (a lambda torch.save cannot pickle), and an export
    whose rename fails; a target already there keeps its bytes."""
    import os

    from afnc_torch import jsonio

    made = _spy_temp_files(monkeypatch)
    with pytest.raises(Exception, match="lambda|pickle"):
        save_checkpoint(tmp_path / "c.pt", make_model(), meta={"f": lambda: 0})
    assert len(made) == 1 and not any(tmp_path.iterdir())  # the temporary file was made, then removed
    replace, seen = os.replace, []

    def failing_replace(src, dst):
        seen.append(os.path.getsize(src))  # the temporary file exists, written
        raise OSError("disk full")

    monkeypatch.setattr(jsonio.os, "replace", failing_replace)
    with pytest.raises(OSError, match="disk full"):
        export_model(tmp_path / "m", make_model())
    assert seen and seen[0] > 0 and not any(tmp_path.iterdir())
    monkeypatch.setattr(jsonio.os, "replace", replace)
    path = save_checkpoint(tmp_path / "c.pt", make_model())
    old = path.read_bytes()
    monkeypatch.setattr(jsonio.os, "replace", failing_replace)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, make_model(u=5))
    assert sorted(tmp_path.iterdir()) == [path] and path.read_bytes() == old


def test_export_overwrites_atomically(tmp_path):
    export_model(tmp_path / "m", make_model(u=2))
    export_model(tmp_path / "m", make_model(u=4, seed=3))
    loaded, card = load_model(tmp_path / "m")
    assert loaded.num_rules == 4 == card["num_rules"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json", "m.safetensors"]


def test_config_dataclass_in_card(tmp_path):
    import dataclasses

    @dataclasses.dataclass
    class Cfg:
        arms: int = 3
        bounds: tuple = (1.0, 2.0)

    export_model(tmp_path / "m", make_model(), config=Cfg())
    assert read_model_card(tmp_path / "m")["config"] == {"arms": 3, "bounds": [1.0, 2.0]}


# ---------------------------------------------------------------------------------------------- resume
def test_checkpoint_round_trip_model_only(tmp_path, dtype):
    model = make_model(dtype=dtype)
    path = save_checkpoint(tmp_path / "c.pt", model, meta={"step": 7})
    target = GFNN(4, 2, dtype=dtype)
    meta = load_checkpoint(path, target)
    assert meta == {"step": 7}
    assert_same_state(target, state(model))


def test_checkpoint_with_optimizer(tmp_path):
    model = make_model()
    opt = torch.optim.Adam([model.weight], lr=0.1)
    model(torch.randn(5, 4, dtype=torch.float64)).square().sum().backward()
    opt.step()
    save_checkpoint(tmp_path / "c.pt", model, optimizer=opt)
    target = make_model(seed=2)
    opt2 = torch.optim.Adam([target.weight], lr=0.1)
    load_checkpoint(tmp_path / "c.pt", target, optimizer=opt2)
    ours, theirs = opt2.state_dict()["state"][0], opt.state_dict()["state"][0]
    torch.testing.assert_close(ours["exp_avg"], theirs["exp_avg"])
    with pytest.raises(CheckpointError, match="no optimizer"):
        load_checkpoint(save_checkpoint(tmp_path / "d.pt", model), target, optimizer=opt2)


@pytest.mark.parametrize("how", ["truncate", "garbage", "foreign", "newer", "no_model", "shape"])
def test_corrupt_checkpoint_rejected_and_target_unchanged(tmp_path, how):
    path = save_checkpoint(tmp_path / "c.pt", make_model(u=3))
    if how == "truncate":
        path.write_bytes(path.read_bytes()[:100])
    elif how == "garbage":
        path.write_bytes(b"not a checkpoint at all")
    else:
        payload = torch.load(path, weights_only=True)
        if how == "foreign":
            payload = {"something": 1}
        elif how == "newer":
            payload["format_version"] = FORMAT_VERSION + 1
        elif how == "no_model":
            del payload["model"]
        elif how == "shape":
            payload["model"]["widths"] = payload["model"]["widths"][:2]
        torch.save(payload, path)
    target = make_model(u=2, seed=4)
    before = state(target)
    with pytest.raises(CheckpointError):
        load_checkpoint(path, target)
    assert_same_state(target, before)


def test_pickled_object_refused(tmp_path):
    """weights_only=True: a checkpoint holding an arbitrary object is rejected, not executed."""
    import fractions

    path = tmp_path / "c.pt"
    torch.save({"kind": "afnc-torch/checkpoint", "format_version": 1, "obj": fractions.Fraction(1, 3)}, path)
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        read_checkpoint(path)


def test_checkpoint_mismatched_network(tmp_path):
    path = save_checkpoint(tmp_path / "c.pt", make_model())
    with pytest.raises(CheckpointError, match="in_features"):
        load_checkpoint(path, GFNN(3, 2, dtype=torch.float64))
    with pytest.raises(CheckpointError, match="no learner"):
        load_checkpoint(path, make_model(), learner=object())
    with pytest.raises(TypeError, match="GFNN"):
        save_checkpoint(tmp_path / "d.pt", torch.nn.Linear(1, 1))


# ---------------------------------------------------------------------------------------------- learner
def _stream(n, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(n, 2, generator=g, dtype=dtype) * 4 - 2
    T = torch.stack([torch.sin(X[:, 0]) * X[:, 1], torch.cos(X[:, 1])], 1)
    return X, T


def _learner(consequents, dtype=torch.float64):
    from afnc_torch.learning import GFNNConfig, GFNNLearner

    cfg = GFNNConfig(schedule="exponential", e_max=0.5, e_min=0.05, k_mf=0.3, k_overlap=1.5, k_err=0.002,
                     consequents=consequents, window=60, forgetting=0.999, input_range=((-2, -2), (2, 2)),
                     scale_inputs=True, max_rules=12)
    model = GFNN(2, 2, dtype=dtype)
    return model, GFNNLearner(model, cfg)


@pytest.mark.parametrize("consequents", ["recursive", "batch"])
def test_resume_continues_identically(tmp_path, consequents):
    """Save mid-stream, resume from the file alone, and the next samples give the identical model."""
    from afnc_torch.checkpoints import resume

    X, T = _stream(50)
    model, learner = _learner(consequents)
    learner.fit(X[:30], T[:30])
    save_checkpoint(tmp_path / "c.pt", model, learner, meta={"seen": 30})
    learner.fit(X[30:], T[30:])
    model2, learner2, meta = resume(tmp_path / "c.pt")
    assert meta == {"seen": 30} and learner2.num_seen == 30
    learner2.fit(X[30:], T[30:])
    assert model2.num_rules == model.num_rules
    assert_same_state(model2, state(model))


def test_load_learner_into_existing_objects_of_another_rule_count(tmp_path):
    X, T = _stream(60)
    model, learner = _learner("recursive")
    learner.fit(X, T)
    save_checkpoint(tmp_path / "c.pt", model, learner)
    model2, learner2 = _learner("recursive")
    learner2.fit(X[:5], T[:5])
    assert model2.num_rules != model.num_rules
    load_checkpoint(tmp_path / "c.pt", model2, learner2)
    assert_same_state(model2, state(model))
    torch.testing.assert_close(learner2.P, learner.P, rtol=0, atol=0)


def test_learner_of_another_config_rejected_and_nothing_changes(tmp_path):
    """The network loads first; when the learner then refuses, both are rolled back."""
    X, T = _stream(60)
    model, learner = _learner("recursive")
    learner.fit(X, T)
    save_checkpoint(tmp_path / "c.pt", model, learner)
    model2, learner2 = _learner("batch")
    learner2.fit(X[:7], T[:7])
    before, seen = state(model2), learner2.num_seen
    with pytest.raises(CheckpointError, match="nothing changed"):
        load_checkpoint(tmp_path / "c.pt", model2, learner2)
    assert_same_state(model2, before)
    assert learner2.num_seen == seen
    learner2.fit(X[7:9], T[7:9])  # still usable


def test_resume_rejects_bad_learner_config(tmp_path):
    from afnc_torch.checkpoints import resume

    model, learner = _learner("recursive")
    X, T = _stream(10)
    learner.fit(X, T)
    path = save_checkpoint(tmp_path / "c.pt", model, learner)
    payload = torch.load(path, weights_only=True)
    payload["learner_config"]["no_such_field"] = 1
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="invalid learner config"):
        resume(path)
    payload["learner_config"] = None
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="no learner config"):
        resume(path)
    payload["model_spec"]["out_features"] = "two"
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="invalid model description"):
        resume(path)


def test_written_files_get_the_usual_permissions(tmp_path):
    import os
    import stat

    umask = os.umask(0)
    os.umask(umask)
    st, card = export_model(tmp_path / "m", make_model())
    ck = save_checkpoint(tmp_path / "c.pt", make_model())
    for p in (st, card, ck):
        assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~umask


def test_export_is_byte_reproducible(tmp_path):
    model = make_model()
    a, _ = export_model(tmp_path / "a", model)
    b, _ = export_model(tmp_path / "b", model)
    assert a.read_bytes() == b.read_bytes()
