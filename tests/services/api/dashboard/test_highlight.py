"""RAPID highlighting: token classes, and every character escaped whatever the module holds."""

from __future__ import annotations

import random
import re

from services.api.dashboard.highlight import highlight, highlight_line

TAG = re.compile(r'<span class="r-[a-z]{2}">|</span>')


def test_token_classes() -> None:
    line = str(highlight_line('  MoveL p10, v100, z1, tool0\\WObj:=wobj0; ! go "there"'))
    assert '<span class="r-fn">MoveL</span>' in line
    assert '<span class="r-nu">10</span>' not in line  # digits inside an identifier stay in it
    assert '<span class="r-op">\\WObj</span>' in line
    assert '<span class="r-cm">! go &#34;there&#34;</span>' in line
    decl = str(highlight_line('PERS tooldata t1:=[TRUE,[[0,0,1.5E2]]]; VAR string s:="a<b";'))
    assert '<span class="r-kw">PERS</span> <span class="r-ty">tooldata</span>' in decl
    assert '<span class="r-nu">1.5E2</span>' in decl
    assert '<span class="r-st">&#34;a&lt;b&#34;</span>' in decl


def test_one_line_out_per_line_in() -> None:
    text = "MODULE M\r\n  PROC main()\n  ENDPROC\nENDMODULE\n"
    assert len(highlight(text)) == 5


def test_nothing_unescaped_whatever_the_text() -> None:
    rng = random.Random(3)
    alphabet = "<>&\"'!\\ab1.=;[]\n\t"
    for _ in range(300):
        text = "".join(rng.choice(alphabet) for _ in range(rng.randint(0, 60)))
        for out in highlight(text):
            # Take away our own tags: what is left must hold no markup character at all
            # (unclosed strings and stray quotes included).
            rest = TAG.sub("", str(out))
            assert not set(rest) & set("<>\"'"), (text, str(out))
