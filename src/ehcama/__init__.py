"""EHCAMA: entropy-enhanced hierarchical graph multi-agent coordination for continuous actions."""

import os as _os
import sys as _sys
from importlib.metadata import PackageNotFoundError, version

# Tensors of 2 MiB and more on transparent huge pages. The graph methods' updates allocate and
# free large temporaries (one row per observed edge) many times per update; with 4 KiB pages
# each first touch of them is a page fault, which cost an N = 50 DHCAMA update on a piled-up
# swarm about a third of its time (README, "Training throughput"). torch reads this variable
# once, when it is first imported, so it is set here only if torch is not imported yet, and
# never over a value the user chose (THP_MEM_ALLOC_ENABLE=0 turns it off). It changes where
# tensors live, not what is computed: runs are bit-identical either way. It needs Linux with
# transparent huge pages in "madvise" or "always" mode (elsewhere nothing changes). Child
# processes inherit it, with a mark that it is this default and not the user's choice.
if "torch" not in _sys.modules and "THP_MEM_ALLOC_ENABLE" not in _os.environ:
    _os.environ["THP_MEM_ALLOC_ENABLE"] = _os.environ["EHCAMA_THP_DEFAULT"] = "1"
huge_pages_by_default = _os.environ.get("EHCAMA_THP_DEFAULT") == "1" and _os.environ.get("THP_MEM_ALLOC_ENABLE") == "1"
"""Whether THP_MEM_ALLOC_ENABLE is ehcama's default (set here or by an ehcama parent process)
rather than a value the user chose."""

try:
    __version__ = version("ehcama")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0.0.0+local"

__all__ = ["__version__"]
