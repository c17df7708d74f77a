"""experiments/policy_class.py: gradient descent on the linear policy's coefficients."""

from pathlib import Path

import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from gpreps.config import CONF_DIR
from tests.experiments import experiment


def test_descent_aims_the_noise_free_cannon_and_saves_what_it_returns(tmp_path, capsys):
    """From the demonstration (one omega for every target) 20 Adam steps through the noise-free
    cannon cut the error on the held-out grid; the saved coefficients are the returned mean's,
    written at the last reporting step, and each report is printed."""
    mod = experiment("policy_class")
    cfg = OmegaConf.load(Path(CONF_DIR) / "task" / "cannon.yaml")
    cfg.angle_noise, cfg.speed_noise = 0.0, 0.0
    task = instantiate(cfg)
    init = task.initial_policy()
    start = torch.cat([init.a[None], init.A.T]).to(torch.float64)
    S = task.eval_contexts().to(torch.float64)
    before = task.error(task.simulate(S, mod.features(S, False) @ start), S).mean()
    save = tmp_path / "coef.pt"
    mean = mod.descend(task, start, 20, False, 0, 0.3, 16, S, 10, str(save))
    after = task.error(task.simulate(S, mean(S)), S).mean()
    assert after < 0.5 * before, (float(before), float(after))
    saved = torch.load(save)
    assert saved["step"] == 20 and not saved["quadratic"]
    u = mod.features((S - saved["mid"]) / saved["half"], False)
    torch.testing.assert_close(u @ saved["coef"], mean(S))
    out = capsys.readouterr().out
    assert "held-out contexts at step 10" in out and "held-out contexts at step 20" in out
