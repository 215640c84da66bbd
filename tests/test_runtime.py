"""The allocator report reads the process memory map."""

from evdg import runtime


def test_names_the_preloaded_allocator(tmp_path):
  maps = tmp_path / "maps"
  maps.write_text("7f00-7f01 r-xp 0 08:01 1 /usr/lib/libc.so.6\n"
                  "7f02-7f03 r-xp 0 08:01 2 /venv/cmeel.prefix/lib/"
                  "libmimalloc.so.3\n")
  assert runtime.active_allocator(str(maps)) == "mimalloc"
  maps.write_text("7f00-7f01 r-xp 0 08:01 1 /usr/lib/libc.so.6\n")
  assert runtime.active_allocator(str(maps)) == "glibc"
  assert runtime.active_allocator(str(tmp_path / "absent")) == "system"


def test_this_process_reports_a_name():
  assert runtime.active_allocator() in ("tcmalloc", "mimalloc", "jemalloc",
                                        "glibc", "system")
