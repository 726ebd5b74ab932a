"""XYZ-Drive architecture: sizes, ablations, tokeniser, explanations, checkpoints, monitor, scores."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mdnex import constants as C
from mdnex.errors import MdnexError
from mdnex.models.xyz_drive import ABLATIONS, build_model, info, tiny
from mdnex.models.xyz_drive.config import XYZDriveConfig, apply_ablation, paper
from mdnex.models.xyz_drive.tokenizer import WordTokenizer, goal_prompt


def _batch(b=2, seed=0, px=112):
    g = torch.Generator().manual_seed(seed)
    return {"camera": torch.rand(b, 3, px, px, generator=g),
            "bev": (torch.rand(b, 13, 256, 256, generator=g) > 0.7).float(),
            "goal": torch.randn(b, 5, generator=g) * 5, "ego": torch.rand(b, 4, generator=g)}


@pytest.fixture(scope="module")
def model():
    m = build_model(tiny())
    m.eval()
    return m


def test_paper_config_sizes_on_meta_device():
    r = info("paper")
    assert r["backbone"]["total"] == 10_670_220_835          # Llama-3.2-11B-Vision, hub image size 560
    assert r["backbone"]["trainable"] == 3_271_684_870      # top 15 decoder layers + final norm
    assert r["tokens"] == {"vision": 256, "map": 64, "goal": 8}
    vit = r["parts"]["vision_encoder"]["total"]
    assert 630e6 < vit < 640e6                               # ViT-H/14 trunk (+ projection to 4096)
    assert 27e6 < r["parts"]["map_encoder"]["total"] < 32e6  # Swin-T over 13 BEV channels


def test_tiny_forward_ranges_and_frozen_split(model):
    out = model(_batch(3), torch.randint(4, 100, (3, 6)))
    assert out["steer_rad"].shape == (3,) and out["expl_logits"].shape[:2] == (3, 6)
    assert (out["steer_rad"].abs() <= 0.6).all() and ((out["speed_norm"] >= 0) & (out["speed_norm"] <= 1)).all()
    m = build_model(tiny())
    m(_batch(2), torch.randint(4, 100, (2, 4)))["expl_logits"].sum().backward()
    layers = m.backbone.text.layers
    assert all(p.grad is None for p in layers[0].parameters())           # frozen lower half
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in layers[-1].parameters())
    assert all(not p.requires_grad for p in m.backbone.lm.model.vision_model.parameters())


def test_every_ablation_builds_and_changes_what_it_claims(model):
    base = tiny()
    assert set(ABLATIONS) == {"A1", "A2", "A3", "B1", "B2", "C1", "C2", "D1", "D2", "E1", "E2", "F1", "F2",
                              "G1", "G2"}
    for aid, ab in ABLATIONS.items():
        cfg = ab.apply(base)
        assert cfg != base and cfg.name == f"tiny-{aid}"
    b = _batch(2)
    a1 = build_model(apply_ablation(base, "A1")).eval()
    moved = dict(b, goal=b["goal"] + 7.0)
    with torch.no_grad():
        assert torch.allclose(a1(b)["steer_rad"], a1(moved)["steer_rad"])         # goal unseen
        a2 = build_model(apply_ablation(base, "A2")).eval()
        assert torch.allclose(a2(b)["steer_rad"], a2(dict(b, bev=1 - b["bev"]))["steer_rad"])  # map unseen
        assert not torch.allclose(model(b)["steer_rad"], model(moved)["steer_rad"])
    route = C.BEV_LAYERS.index("route")
    rerouted = b["bev"].clone()
    rerouted[:, route] = 1 - rerouted[:, route]
    with torch.no_grad():  # A1: no route anywhere: neither the goal nor the BEV route layer moves it
        assert torch.allclose(a1(b)["steer_rad"], a1(dict(b, bev=rerouted))["steer_rad"])
        assert not torch.allclose(model(b)["steer_rad"], model(dict(b, bev=rerouted))["steer_rad"])
        a3 = build_model(apply_ablation(base, "A3")).eval()  # vision only: no map, goal or ego token
        blind = dict(b, bev=1 - b["bev"], goal=b["goal"] + 7.0, ego=b["ego"] + 1.0)
        assert torch.allclose(a3(b)["steer_rad"], a3(blind)["steer_rad"])
        assert torch.allclose(a3(b)["speed_norm"], a3(blind)["speed_norm"])
    d1 = build_model(apply_ablation(base, "D1"))  # every backbone parameter, embeddings and LM head included
    assert not any(p.requires_grad for p in d1.backbone.parameters())
    assert build_model(apply_ablation(base, "C2")).vision.spec.kind == "resnet"
    with torch.no_grad():
        for aid in ("B1", "B2", "C1", "C2", "D2", "E1", "E2"):
            out = build_model(apply_ablation(base, aid)).eval()(b)
            assert torch.isfinite(out["steer_rad"]).all(), aid
    with pytest.raises(MdnexError):
        apply_ablation(base, "Z9")


def test_config_roundtrip_and_validation():
    c = apply_ablation(tiny(), "E1")
    assert XYZDriveConfig.from_dict(c.to_dict()) == c
    assert paper().map_px == 256 and c.map_px == 64
    with pytest.raises(ValueError):
        tiny().replace(fusion="sum")
    with pytest.raises(ValueError):
        tiny().replace(map_resolution_mpp=0.2)


def test_goal_prompt_and_tokeniser():
    p = goal_prompt(12.34, -5.0, np.radians(17.2))
    assert p == "<goal> east=12.3m, north=-5.0m, yaw=17\u00b0 </goal>"
    tok = WordTokenizer.bundled()
    ids = tok.encode(p)
    assert tok.unk_id not in ids and ids[0] == tok.index["<goal>"]
    assert tok.decode(tok.encode("The car slows down because the light turned red") + [tok.eos_id, 9]) == \
        "the car slows down because the light turned red"


def test_generate_gives_text_per_sample(model):
    out, texts = model.generate(_batch(2), max_new_tokens=5)
    assert len(texts) == 2 and all(isinstance(t, str) for t in texts)


def test_checkpoint_roundtrip_and_bad_files(tmp_path, model):
    from mdnex.models.xyz_drive.checkpoint import load_checkpoint, save_checkpoint

    p = save_checkpoint(tmp_path / "m.safetensors", model, {"command": "test"})
    m2, side, _ = load_checkpoint(p)
    b = _batch(2)
    with torch.no_grad():
        assert torch.equal(model(b)["steer_rad"], m2.eval()(b)["steer_rad"])
    assert side["command"] == "test" and side["vocab"][:4] == ["<pad>", "<bos>", "<eos>", "<unk>"]
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(p.read_bytes()[:1000])
    (tmp_path / "bad.json").write_bytes((tmp_path / "m.json").read_bytes())
    with pytest.raises(MdnexError, match="bad.safetensors"):
        load_checkpoint(bad)
    sd = {k: v.clone() for k, v in model.state_dict().items()}
    from safetensors.torch import save_file

    sd["act_head.mlp.1.weight"][0, 0] = float("nan")
    save_file(sd, str(tmp_path / "nan.safetensors"))
    (tmp_path / "nan.json").write_bytes((tmp_path / "m.json").read_bytes())
    with pytest.raises(MdnexError, match="NaN"):
        load_checkpoint(tmp_path / "nan.safetensors")


def test_monitor_geometry_and_override():
    from mdnex.format.records import VehicleSpec
    from mdnex.metrics.rules import load_rules
    from mdnex.models.xyz_drive.monitor import (
        CollisionMonitor,
        contact_labels,
        footprint_corners,
        override_actions,
        rollout_ego,
    )

    rules = load_rules().rollout
    bev = np.zeros((2, 13, 256, 256), np.uint8)
    bev[:, 0, :, 100:156] = 1                           # a 5.6 m wide straight corridor
    poses = rollout_ego(np.array([6.0, 6.0]), np.array([0.0, 0.4]), np.array([0.2, 0.2]), 2.588, rules)
    assert np.allclose(poses[0, -1], [12.0, 0.0, 0.0], atol=1e-6)
    corners = footprint_corners(poses, VehicleSpec())
    assert contact_labels(bev, corners).tolist() == [False, True]
    mon = CollisionMonitor(8)
    with torch.no_grad():
        mon.head[-1].bias.fill_(20.0)                   # a monitor that always predicts contact
    geo = np.array([[4.084, 1.73, 1.35]] * 2)
    s, u, p, kind = override_actions(mon, bev, np.array([6.0, 6.0]), np.array([0.0, 0.1]), np.array([0.2, 0.2]),
                                     np.array([0.9, 0.1]), geo, np.array([2.588] * 2), rules)
    assert kind.tolist() == ["none", "brake"] and u[1] == 0.0 and u[0] == 0.2 and s[1] == 0.1
    # the all-zero "no map" crop of a map-less episode: nothing to judge, so no override
    bev[1] = 0
    s, u, p, kind = override_actions(mon, bev, np.array([6.0, 6.0]), np.array([0.0, 0.1]), np.array([0.2, 0.2]),
                                     np.array([0.1, 0.1]), geo, np.array([2.588] * 2), rules)
    assert kind.tolist() == ["brake", "none"] and u[1] == 0.2 and s[1] == 0.1


def test_explanation_scores():
    from mdnex.metrics.explain import (
        bleu4,
        cider_lite,
        consistency,
        executed_maneuvers,
        overlap_scores,
        rouge_l,
        stated_maneuver,
    )

    assert stated_maneuver("The car slows down because the light is red") == "slow"
    assert stated_maneuver("turning left at the junction") == "turn_left"
    assert stated_maneuver("nothing to say") is None
    v = np.r_[np.full(30, 10.0), np.linspace(10, 0, 20), np.zeros(10)]
    done = executed_maneuvers(v, np.zeros(60))
    assert done[0] == "follow" and done[25] == "slow" and done[-1] == "stop"
    yaw = np.linspace(0, 1.0, 60)
    assert executed_maneuvers(np.full(60, 8.0), yaw)[0] == "turn_left"
    c = consistency(["slow", "follow", None], ["stop", "turn_left", "follow"])
    assert c["consistency"] == pytest.approx(1 / 3) and c["parsed_share"] == pytest.approx(2 / 3)
    ref = [["the car slows down because the light ahead is red"]]
    assert bleu4(["the car slows down because the light ahead is red"], ref) == pytest.approx(1.0)
    assert bleu4(["a dog"], ref) == 0.0
    assert rouge_l(["the car slows down"], ref) > rouge_l(["a red car"], ref)
    refs = ref + [["the car turns left to follow the route"]]
    assert cider_lite(["the car slows down because the light ahead is red", "the car turns left"], refs) > \
        cider_lite(["the car turns left", "the car slows down"], refs)
    o = overlap_scores(["x", "the car slows down"], [[], ["the car slows down"]])
    assert o["n_with_reference"] == 1 and o["rouge_l"] == pytest.approx(1.0)


def test_score_explanations_of_a_run():
    from mdnex.metrics.explain import score_explanations

    v = np.r_[np.full(30, 10.0), np.linspace(10, 0, 20), np.zeros(10)]
    r = score_explanations(["the car keeps following the lane", "the car slows down", "the car turns left"],
                           np.array([0, 30, 55]), v, np.zeros(60),
                           references=[[], ["the car slows down because the light is red"], []])
    assert r["consistency"] == pytest.approx(2 / 3) and r["n_with_reference"] == 1 and r["rouge_l"] > 0.5


def test_residual_speed_head_stays_near_the_current_speed(model):
    b = _batch(2)
    b["ego"][:, 0] = torch.tensor([0.0, 15.0])
    with torch.no_grad():
        u = model(b)["speed_norm"]
    assert u[0] <= 0.1 + 1e-6 and abs(float(u[1]) - 0.5) <= 0.1 + 1e-6
    absolute = build_model(tiny().replace(speed_residual=False)).eval()
    with torch.no_grad():
        assert ((absolute(b)["speed_norm"] > 0) & (absolute(b)["speed_norm"] < 1)).all()


def test_standstill_hold_zeroes_creeping_commands_only():
    from mdnex.metrics.rules import load_rules
    from mdnex.models.xyz_drive.plugin import STANDSTILL_MPS, XYZDrivePlugin

    v_max = load_rules().rollout.v_max_mps
    u = np.array([0.0, 0.5, 0.79, 0.81, 5.0]) / v_max
    held = XYZDrivePlugin(standstill_mps=0.8)._hold_standstill(u)
    assert held.tolist() == [0.0, 0.0, 0.0, u[3], u[4]]
    assert np.array_equal(XYZDrivePlugin(standstill_mps=0.0)._hold_standstill(u), u)   # 0 turns it off
    assert XYZDrivePlugin().standstill_mps == STANDSTILL_MPS == 0.0                      # off by default
    with pytest.raises(MdnexError, match="standstill_mps"):
        XYZDrivePlugin(standstill_mps=float("nan"))
