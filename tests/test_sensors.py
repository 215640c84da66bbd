"""Tests for evdg.core.sensors: the paper's table, the sets, validation."""

import pytest

from evdg.core import sensors


def test_paper_table_values():
  c = sensors.PAPER_CONFIGS
  assert len(c) == 14
  assert list(c) == ["base"] + [f"e{i}" for i in range(1, 14)]
  # base uses 0.01 ms, not the 10 ms printed in Table 1.
  assert c["base"].refractory_us == 10.0
  assert (c["e4"].refractory_us, c["e5"].refractory_us,
          c["e6"].refractory_us) == (10_000.0, 25_000.0, 50_000.0)
  assert (c["e11"].pos_threshold, c["e11"].neg_threshold) == (1.0, 0.5)
  assert (c["e13"].pos_threshold, c["e13"].neg_threshold) == (0.3, 0.9)
  assert c["e12"].fov_deg == 65.0 and c["e13"].fov_deg == 130.0
  assert c["e10"].refractory_us == 50_000.0 and c["e10"].fov_deg == 45.0
  assert [c[f"e{i}"].fov_deg for i in (7, 8, 9)] == [45.0, 135.0, 160.0]
  assert [c[f"e{i}"].pos_threshold for i in (1, 2, 3)] == [0.25, 0.75, 1.0]
  assert all(x.log_eps == 1e-3 and not x.has_noise for x in c.values())
  assert c["base"].refractory_ns == 10_000


def test_sets_partition_the_configs():
  assert sensors.TRAIN_SET == ("base", "e1", "e3", "e4", "e6", "e7", "e9")
  assert sensors.TEST_SETS[1] == sensors.TRAIN_SET
  tested = [n for k in (1, 2, 3, 4) for n in sensors.TEST_SETS[k]]
  assert sorted(tested) == sorted(sensors.PAPER_CONFIGS)
  assert sensors.distinct_fovs() == (45.0, 65.0, 90.0, 130.0, 135.0, 160.0)


@pytest.mark.parametrize("field,value,needle", [
    ("pos_threshold", 0.0, "pos_threshold > 0"),
    ("neg_threshold", -0.1, "neg_threshold > 0"),
    ("refractory_us", -1.0, "refractory_us >= 0"),
    ("fov_deg", 180.0, "0 < fov_deg < 180"),
    ("fov_deg", 0.0, "0 < fov_deg < 180"),
    ("log_eps", 0.0, "log_eps > 0"),
    ("sigma_pos", -0.01, "sigma_pos >= 0"),
    ("sigma_neg", float("nan"), "sigma_neg >= 0"),
    ("pos_threshold", "0.5", "must be a number"),
])
def test_invalid_settings_name_the_field(field, value, needle):
  with pytest.raises(ValueError, match=field) as e:
    sensors.PAPER_CONFIGS["base"].replace(**{field: value})
  assert needle in str(e.value)


def test_frozen_and_lookup():
  base = sensors.get("E_base")
  with pytest.raises(Exception):
    base.pos_threshold = 1.0  # frozen
  assert sensors.get("E3") is sensors.PAPER_CONFIGS["e3"]
  with pytest.raises(ValueError, match="unknown sensor configuration"):
    sensors.get("e14")
  assert base.focal_px(1280) == pytest.approx(640.0)
  assert sensors.get("e7").focal_px(1280) == pytest.approx(1545.1, abs=0.1)


def test_config_dict_round_trip():
  cd = sensors.sensor_config_dict("e11")
  cd.refractory_us = 123.0
  s = sensors.get(cd.to_dict())
  assert s.refractory_us == 123.0 and s.pos_threshold == 1.0
  with pytest.raises(ValueError, match="unknown SensorConfig fields"):
    sensors.SensorConfig.from_mapping({**s.to_dict(), "gain": 2})


def test_mixture():
  names, w = sensors.parse_mixture(sensors.mixture_config_dict())
  assert names == sensors.TRAIN_SET and w == pytest.approx([1 / 7] * 7)
  names, w = sensors.parse_mixture(
      sensors.mixture_config_dict(["base", "e3"], [3, 1]))
  assert w == pytest.approx([0.75, 0.25])
  with pytest.raises(ValueError):
    sensors.mixture_config_dict(["base"], [1, 2])
  with pytest.raises(ValueError):
    sensors.mixture_config_dict(["nope"])


def test_parse_names():
  assert sensors.parse_names("all") == list(sensors.ALL_CONFIGS)
  assert sensors.parse_names("base, E3,e7") == ["base", "e3", "e7"]
  with pytest.raises(ValueError, match="unknown sensor configuration"):
    sensors.parse_names("base,e99")
  with pytest.raises(ValueError, match="more than once"):
    sensors.parse_names("e1,e1")
  with pytest.raises(ValueError, match="comma-separated"):
    sensors.parse_names("base,,e1")
