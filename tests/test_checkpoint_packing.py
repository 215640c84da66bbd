"""Checkpoints store a state as one array per dtype and restore it exactly;
checkpoints of one array per leaf (evdg before the packing) still load."""

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest

from evdg.training import checkpoint as ckpt_lib
from evdg.training import checkpoint_packing as packing


def _state(seed=0):
  rng = np.random.default_rng(seed)
  return {
      "params": {f"w{i}": jnp.asarray(rng.normal(size=(i + 1, 3)),
                                      jnp.float32) for i in range(12)},
      "step": jnp.int32(7),
      "rng": jnp.asarray([1, 2], jnp.uint32),
      "scalar": jnp.float32(0.5),
      "mask": jnp.asarray([True, False, True]),
      "empty": jnp.zeros((0, 4), jnp.float32),
  }


def _equal(a, b):
  jax.tree.map(lambda x, y: (np.testing.assert_array_equal(x, y),
                             np.testing.assert_equal(np.asarray(x).dtype,
                                                     np.asarray(y).dtype)),
               a, b)


def test_pack_unpack_round_trip():
  state = _state()
  packed, layout = packing.pack(state)
  assert layout["apart"] == [] and set(packed["apart"]) == set()
  # One flat array per dtype, holding every element in tree order.
  assert sorted(packed["flat"]) == ["bool", "float32", "int32", "uint32"]
  only_empty, lay = packing.pack({"e": jnp.zeros((0,), jnp.int8),
                                  "w": jnp.ones((2,))})
  assert list(only_empty["flat"]) == ["float32"]  # orbax refuses empties
  np.testing.assert_array_equal(
      packing.unpack(only_empty, {"e": jnp.zeros((0,), jnp.int8),
                                  "w": jnp.ones((2,))}, lay)["w"], [1, 1])
  n = sum(x.size for x in jax.tree.leaves(state) if x.dtype == jnp.float32)
  assert packed["flat"]["float32"].shape == (n,)
  template = packing.abstract(jax.eval_shape(lambda: state), layout)
  assert jax.tree.map(np.shape, template["flat"]) == jax.tree.map(
      np.shape, packed["flat"])
  back = packing.unpack(packed, jax.eval_shape(lambda: state), layout)
  _equal(back, state)
  assert jax.tree.structure(back) == jax.tree.structure(state)


def test_a_layout_of_another_state_is_refused():
  packed, layout = packing.pack(_state())
  other = dict(_state(), extra=jnp.zeros((5,), jnp.int8))
  with pytest.raises(ValueError, match="dtypes"):
    packing.abstract(other, layout)
  bigger = dict(_state(), params={"w": jnp.zeros((100,), jnp.float32)})
  with pytest.raises(ValueError, match="short|longer"):
    packing.unpack(packed, bigger, layout)
  with pytest.raises(ValueError, match="version"):
    packing.abstract(_state(), dict(layout, version=99))


def test_checkpointer_saves_few_arrays_and_restores_exactly(tmp_path):
  state = _state(1)
  ck = ckpt_lib.Checkpointer(tmp_path, keep=2)
  ck.save(3, state, {"sampler": {"step": 3}})
  got, meta = ck.restore(3, state)
  ck.close()
  _equal(got, state)
  assert meta == {"sampler": {"step": 3}}  # evdg's own keys stripped
  saved = ocp.StandardCheckpointer().metadata(
      tmp_path / "checkpoints" / "3" / "state")
  tree = getattr(saved, "item_metadata", saved)
  assert len(jax.tree.leaves(tree)) == 4  # not the state's 17 leaves


def test_checkpoints_of_one_array_per_leaf_still_load(tmp_path):
  """A checkpoint written before the packing (the state as orbax's own
  tree, meta without a layout) restores and verifies as before."""
  state = _state(2)
  del state["empty"]  # orbax's own tree format refuses empty arrays
  ck = ckpt_lib.Checkpointer(tmp_path, keep=2)
  meta = {"sampler": {"step": 5},
          "_verify": ckpt_lib.state_checksum(state)}
  ck.manager.save(5, args=ocp.args.Composite(
      state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)),
                  force=True)
  ck.manager.wait_until_finished()
  got, meta = ck.restore(5, state)
  ck.close()
  _equal(got, state)
  assert meta == {"sampler": {"step": 5}}


def test_a_leading_part_of_the_state_restores_verified(tmp_path):
  """A reader that knows the state's leading leaves only (a model restored
  without its run's simulator or sensor state, which a TrainState keeps
  last) gets them exactly; the rest is read and checked with the whole."""
  state = {"a": _state(), "z_extra": {"sim": jnp.arange(5, dtype=jnp.uint8),
                                      "sensor": jnp.ones((3,), jnp.float32)}}
  ckpt = ckpt_lib.Checkpointer(tmp_path / "ckpt")
  ckpt.save(3, state, {"k": 1})
  got, meta = ckpt.restore(3, {"a": _state(1)}, leading=True)
  _equal(got, {"a": state["a"]})
  assert meta["k"] == 1
  # Without `leading` the structures must match.
  with pytest.raises(ckpt_lib.CheckpointError):
    ckpt.restore(3, {"a": _state(1)})
  # A reader whose leaves are not the saved ones' beginning is refused.
  with pytest.raises(ckpt_lib.CheckpointError, match="leaf"):
    ckpt.restore(3, {"b": jnp.zeros((9, 9), jnp.float32)}, leading=True)
  ckpt.close()
  _, layout = packing.pack(state)
  with pytest.raises(ValueError, match="does not list its leaves"):
    packing.saved_leaves(jax.tree.leaves(_state()),
                         {k: v for k, v in layout.items() if k != "leaves"})
