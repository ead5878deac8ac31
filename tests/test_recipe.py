import torch

from lightning_app.recipe import RECIPE_STEPS, finetune, recipe_steps
from oasis_modules import OASISDC


def test_recipe_steps_grow_with_the_subset():
    assert [recipe_steps(s) for s in (1, 5, 10, 50, 100, 1000)] == [
        RECIPE_STEPS[1],
        RECIPE_STEPS[1],
        RECIPE_STEPS[10],
        RECIPE_STEPS[10],
        RECIPE_STEPS[100],
        RECIPE_STEPS[100],
    ]
    assert RECIPE_STEPS[1] <= RECIPE_STEPS[10] <= RECIPE_STEPS[100]


def test_finetune_selects_on_held_out_subset_frames_and_returns_a_working_model(tmp_path):
    pool = {"kind": "street", "height": 48, "width": 96, "size": 12, "seed": 0}
    model = OASISDC(d_max=80.0)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    trained, seconds = finetune(10, pool, 0, tmp_path, steps=4, crop=(32, 48), model=model, validations=2)
    assert trained is model and not trained.training and seconds > 0
    assert any(not torch.equal(before[k], v) for k, v in trained.state_dict().items())
    assert list((tmp_path / "checkpoints").glob("*.ckpt"))  # the selection checkpoint of the held-out frames
    assert list((tmp_path / "subsets").glob("*.txt"))  # the drawn subset, written for reuse
    image, sparse = torch.rand(1, 3, 48, 96), torch.zeros(1, 1, 48, 96)
    sparse[..., ::3, ::4] = 10.0
    with torch.no_grad():
        out = trained(image, sparse, 1.0 / (5.0 + torch.rand(1, 1, 48, 96)))
    assert torch.isfinite(out.depth).all()


def test_one_shot_keeps_its_last_step(tmp_path):
    pool = {"kind": "indoor", "height": 32, "width": 48, "size": 4, "seed": 1}
    trained, _ = finetune(1, pool, 1, tmp_path, steps=2, crop=(16, 16))
    assert trained.d_max == 10.0 and not (tmp_path / "checkpoints").exists()


def test_recipe_trains_the_residual_only_with_more_than_one_frame(tmp_path):
    from lightning_app.recipe import RECIPE_TRAIN_RESIDUAL, recipe_trains_residual

    assert [recipe_trains_residual(s) for s in (1, 5, 10, 100)] == [False, False, True, True]
    assert RECIPE_TRAIN_RESIDUAL[1] is False
    pool = {"kind": "indoor", "height": 32, "width": 48, "size": 4, "seed": 1}
    model = OASISDC(d_max=10.0)
    head_before = {k: v.clone() for k, v in model.head.state_dict().items()}
    trained, _ = finetune(1, pool, 1, tmp_path, steps=3, crop=(16, 16), model=model)
    after = trained.head.state_dict()
    assert torch.equal(after["residual.weight"], head_before["residual.weight"])  # still zero: D0 = P
    assert not torch.equal(after["encoder.0.0.weight"], head_before["encoder.0.0.weight"])  # the features learn


def test_the_synthetic_configs_follow_the_recipe():
    from _configs import composed

    from lightning_app.commands._args import CONFIG_DIR
    from lightning_app.recipe import recipe_trains_residual

    for kind in ("street", "indoor"):
        for shots in (1, 10, 100):
            cfg = composed(CONFIG_DIR / f"synthetic_{kind}_{shots}shot.yaml")
            assert cfg["trainer"]["max_steps"] == recipe_steps(shots), (kind, shots)
            assert cfg["model"].get("train_residual", True) == recipe_trains_residual(shots), (kind, shots)
