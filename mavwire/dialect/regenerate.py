"""Regenerate the committed pymavlink bindings from the dialect XML, reproducibly.

Run ``python -m mavwire.dialect.regenerate`` after editing ``mqs.xml``; the test
``tests/test_wire_dialect.py`` regenerates into a temporary folder and compares byte for byte.
pymavlink's Python generator embeds only the XML files' base names (no paths, no dates), so the
output depends on the XML and the pymavlink version alone; the generator's progress printing is
swallowed.
"""

from __future__ import annotations

import contextlib
import io
import sys
from pathlib import Path

from pymavlink.generator import mavgen, mavparse

DIALECT_DIR = Path(__file__).resolve().parent
DIALECT_XML = DIALECT_DIR / "mqs.xml"
GENERATED_PY = DIALECT_DIR.parent / "generated" / "mqs.py"


def regenerate(output_py: Path = GENERATED_PY, dialect_xml: Path = DIALECT_XML) -> Path:
    """Generate MAVLink 2 Python bindings for ``dialect_xml`` into ``output_py``; return the path.

    Raises RuntimeError if pymavlink's generator (with XML schema validation) rejects the XML.
    """
    output_py.parent.mkdir(parents=True, exist_ok=True)
    opts = mavgen.Opts(
        str(output_py), wire_protocol=mavparse.PROTOCOL_2_0, language="Python3", validate=True
    )
    log = io.StringIO()
    with contextlib.redirect_stdout(log):
        ok = mavgen.mavgen(opts, [str(dialect_xml)])
    if not ok:
        raise RuntimeError(f"mavgen rejected {dialect_xml}:\n{log.getvalue()}")
    return output_py


if __name__ == "__main__":
    out = regenerate(Path(sys.argv[1]) if len(sys.argv) > 1 else GENERATED_PY)
    print(f"wrote {out}")
