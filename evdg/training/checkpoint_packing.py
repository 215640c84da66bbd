"""A pytree's leaves packed into one flat array per dtype, for checkpoints.

orbax (through TensorStore) pays a fixed cost per array it writes or reads,
whatever the array's size, and a train state has ~870 leaves (parameters,
Adam's two moments, batch statistics): packed, a save or restore costs a
few arrays' worth (measured: benchmarks/RESULTS.md, 2026-12-17). `pack` turns
the leaves that every process holds whole (replicated, or on one device)
into one 1-D array per dtype, in tree order; leaves split over devices or
processes (the recurrent stream states, sharded by batch row) stay arrays
of their own, so that each process still writes and reads only its
shards. `unpack` inverts it against the state's abstract structure.

The layout (which dtypes, which leaves kept apart, every leaf's dtype and
shape) is a small JSON object saved with the checkpoint's metadata;
`unpack` needs it, and `abstract` turns it into the restore template.
`saved_leaves` lets a reader restore the leading part of a state.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np

LAYOUT_VERSION = 1


def _whole_on_host(x) -> bool:
  """Whether this process can read the leaf's full value."""
  if isinstance(x, jax.Array):
    return x.is_fully_replicated or x.is_fully_addressable
  return True


def _host(x) -> np.ndarray:
  """The full value of a leaf `_whole_on_host` accepts, as numpy."""
  if isinstance(x, jax.Array) and not x.is_fully_addressable:
    x = x.addressable_data(0)  # replicated: any local copy is all of it
  return np.asarray(x)


def pack(state: Any) -> tuple[dict, dict]:
  """(packed pytree, layout) of `state`.

  Args:
    state: a pytree of arrays (jax or numpy).

  Returns:
    packed: {"flat": {dtype name: 1-D numpy array}, "apart": {"i": leaf}}:
      the leaves in tree order, raveled and concatenated per dtype, and
      the leaves this process does not hold whole, keyed by their index in
      `jax.tree.leaves(state)`.
    layout: {"version", "dtypes": names in packing order, "apart":
      indices}: JSON, saved beside the checkpoint for `unpack`.
  """
  leaves = jax.tree.leaves(state)
  whole = [_whole_on_host(x) for x in leaves]
  by_dtype: dict[str, list[np.ndarray]] = {}
  for x, w in zip(leaves, whole):
    if w:
      a = _host(x)
      by_dtype.setdefault(a.dtype.name, []).append(a.reshape(-1))
  # orbax refuses empty arrays: a dtype whose leaves are all empty has none.
  flat = {name: np.concatenate(parts) for name, parts in by_dtype.items()
          if sum(p.size for p in parts)}
  apart = {str(i): x for i, (x, w) in enumerate(zip(leaves, whole))
           if not w}
  layout = {"version": LAYOUT_VERSION, "dtypes": list(flat),
            "apart": sorted(int(i) for i in apart),
            # Every leaf's dtype and shape: a reader that knows only a
            # leading part of the state (`saved_leaves`) reads the rest.
            "leaves": [[np.dtype(x.dtype).name, [int(d) for d in x.shape]]
                       for x in leaves]}
  return {"flat": flat, "apart": apart}, layout


def saved_leaves(prefix_leaves, layout: dict) -> list:
  """Every saved leaf, for a reader whose state is a leading part of the
  saved one (e.g. a model restored for evaluation from a run whose state
  also holds its simulator's or sensor's state, which come last).

  Args:
    prefix_leaves: the reader's leaves (`jax.tree.leaves` of its abstract
      state), the first leaves of the saved state.
    layout: what `pack` returned with the saved state.

  Returns:
    `prefix_leaves` followed by a `jax.ShapeDtypeStruct` per further saved
    leaf: the leaves to `abstract` and `unpack` against.

  Raises:
    ValueError: a layout without the leaves' list (saved before it was
      recorded), the reader's leaves not the saved ones' beginning, or a
      further leaf kept apart (split over processes).
  """
  saved = layout.get("leaves")
  if saved is None:
    raise ValueError("the checkpoint does not list its leaves (saved by an "
                     "older evdg): restore it with the run's whole state")
  if len(prefix_leaves) > len(saved):
    raise ValueError(f"the state has {len(prefix_leaves)} leaves, the "
                     f"checkpoint {len(saved)}")
  for i, (x, (dtype, shape)) in enumerate(zip(prefix_leaves, saved)):
    if np.dtype(x.dtype).name != dtype or tuple(x.shape) != tuple(shape):
      raise ValueError(f"leaf {i} is {np.dtype(x.dtype).name}{list(x.shape)}"
                       f" in the state, {dtype}{shape} in the checkpoint")
  extra = range(len(prefix_leaves), len(saved))
  if set(extra) & set(layout["apart"]):
    raise ValueError("the checkpoint's further leaves are split over "
                     "processes: restore it with the run's whole state")
  return list(prefix_leaves) + [
      jax.ShapeDtypeStruct(tuple(saved[i][1]), np.dtype(saved[i][0]))
      for i in extra]


def abstract(abstract_state: Any, layout: dict) -> dict:
  """The restore template of a packed checkpoint.

  Args:
    abstract_state: the state's structure (arrays or
      `jax.ShapeDtypeStruct`s, with shardings where they matter).
    layout: what `pack` returned with the saved state.

  Returns:
    {"flat": {dtype: numpy array of the packed size}, "apart": {"i":
    ShapeDtypeStruct with the leaf's sharding}}.

  Raises:
    ValueError: the layout is of an unknown version, or does not fit the
      structure (another model's checkpoint).
  """
  if layout.get("version") != LAYOUT_VERSION:
    raise ValueError(f"packed checkpoint layout version "
                     f"{layout.get('version')!r}; this evdg reads "
                     f"{LAYOUT_VERSION}")
  leaves = jax.tree.leaves(abstract_state)
  apart = set(layout["apart"])
  if apart and max(apart) >= len(leaves):
    raise ValueError("the checkpoint has more leaves than the state")
  sizes: dict[str, int] = {}
  for i, x in enumerate(leaves):
    n = int(np.prod(x.shape, dtype=np.int64))
    if i not in apart and n:
      name = np.dtype(x.dtype).name
      sizes[name] = sizes.get(name, 0) + n
  if sorted(sizes) != sorted(layout["dtypes"]):
    raise ValueError(f"the checkpoint packs dtypes {layout['dtypes']}, the "
                     f"state has {sorted(sizes)}")
  flat = {name: np.zeros((sizes[name],), np.dtype(name))
          for name in layout["dtypes"]}
  parts = {}
  for i in sorted(apart):
    x = leaves[i]
    parts[str(i)] = jax.ShapeDtypeStruct(x.shape, x.dtype,
                                         sharding=getattr(x, "sharding",
                                                          None))
  return {"flat": flat, "apart": parts}


def _place(value: np.ndarray, like) -> jax.Array:
  """`value` as a jax array with `like`'s sharding (default device when it
  has none); every process passes the same full value."""
  sharding = getattr(like, "sharding", None)
  if sharding is None:
    return jax.numpy.asarray(value)
  return jax.make_array_from_callback(value.shape, sharding,
                                      lambda idx: value[idx])


def unpack(packed: dict, abstract_state: Any, layout: dict) -> Any:
  """The state `pack` packed, shaped and placed like `abstract_state`.

  Args:
    packed: the restored {"flat", "apart"} tree.
    abstract_state: as in `abstract`.
    layout: as in `abstract`.

  Returns:
    A pytree with `abstract_state`'s structure; each leaf a jax array of
    its shape and dtype, with its sharding where it has one.

  Raises:
    ValueError: the packed sizes do not add up to the structure's.
  """
  leaves, treedef = jax.tree.flatten(abstract_state)
  apart = set(layout["apart"])
  flats = {name: np.asarray(a) for name, a in packed["flat"].items()}
  offsets = {name: 0 for name in flats}
  out = []
  for i, x in enumerate(leaves):
    if i in apart:
      out.append(packed["apart"][str(i)])
      continue
    n = int(np.prod(x.shape, dtype=np.int64))
    if n == 0:
      out.append(_place(np.zeros(x.shape, x.dtype), x))
      continue
    name = np.dtype(x.dtype).name
    if name not in flats:
      raise ValueError(f"the checkpoint packs no {name} array")
    flat = flats[name]
    start = offsets[name]
    if start + n > flat.shape[0]:
      raise ValueError(f"packed {name} array too short for the state")
    out.append(_place(flat[start:start + n].reshape(x.shape), x))
    offsets[name] = start + n
  for name, used in offsets.items():
    if used != flats[name].shape[0]:
      raise ValueError(f"packed {name} array longer than the state needs")
  return jax.tree.unflatten(treedef, out)
