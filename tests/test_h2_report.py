"""experiments.h2_report: the loss share from a metrics log; refusing a run
without S5 layers. The record of a trained run (every S5 layer, energies
equal to the loss's regulariser) is checked on test_train's SSMS smoke run
(slow: an SSMS model's initialisation alone takes a minute on 2 cores)."""

import pytest

from experiments import h2_report


def test_loss_shares_first_and_last_training_rows():
  rows = [{"step": 1, "train/total_loss": 10.0, "train/h2": 0.5},
          {"step": 2, "val/AP": 0.1},
          {"step": 3, "train/total_loss": 4.0, "train/h2": 0.2}]
  assert h2_report.loss_shares(rows, 2.0) == pytest.approx((0.1, 0.1))
  # Weight 0 logs no H2 term: its share is 0.
  assert h2_report.loss_shares([{"train/total_loss": 3.0}], 0.0) == (0, 0)
  assert h2_report.loss_shares([], 1.0) == (0.0, 0.0)


def test_an_lstm_run_is_refused(monkeypatch, tmp_path):
  from configs import joint  # pylint: disable=g-import-not-at-top
  cfg = joint.get_config("smoke")
  monkeypatch.setattr(h2_report.ckpt_lib, "load_trained",
                      lambda wd, which: (cfg, None, {"params": {}}, 1,
                                         (8, 8)))
  with pytest.raises(ValueError, match="no S5 layers"):
    h2_report.report(tmp_path)



def test_imports_beside_the_other_experiments_and_needs_workdirs(capsys):
  # Its flags are its own: no clash with experiments.frequency's globals.
  from experiments import frequency  # pylint: disable=g-import-not-at-top,unused-import
  with pytest.raises(SystemExit):
    h2_report.main([])
  assert "--workdirs is required" in capsys.readouterr().err
