"""Run mutmut with the editable install's import hook removed.

mutmut imports the mutated copy of the package from mutants/ by putting that directory first on sys.path; the
import hook of an editable install (``pip install -e``) comes before sys.path and would send every import back to
the checkout, so no mutant would ever run. Arguments are mutmut's (``run``, ``results``, ``show NAME``, ...).
"""

import sys

sys.meta_path[:] = [finder for finder in sys.meta_path if "__editable__" not in type(finder).__module__]

from mutmut.__main__ import cli  # noqa: E402  (after the import hook is gone)

cli()
