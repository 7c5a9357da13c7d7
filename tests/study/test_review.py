"""The review page (forestgen review, forestgen.study.review): self-contained, rendered in headless Chromium
(Debian's package) with the network blocked, and its figures are the JSON beside it."""

from __future__ import annotations

import json
import re
import subprocess
from html.parser import HTMLParser

import pytest

from forestgen.cli import main
from forestgen.study.review import SERIES, STRIDES, svg_x, svg_y

from helpers import tool_or_skip

SUBJECT = "2014001"


@pytest.fixture(scope="module")
def pages(tmp_path_factory):
    """A release (a base on the other subjects adapted on the subject's C4/l) and a device-fitted trial
    awaiting the clinic, each reviewed: (folder of the release's page, folder of the trial's page)."""
    d = tmp_path_factory.mktemp("review")
    assert main(["train", "--exclude-subjects", SUBJECT, "--n-estimators", "10", "--max-depth", "6", "--quiet",
                 "--out", str(d / "m.npz")]) == 0
    assert main(["adapt", str(d / "m.npz"), "--subject", SUBJECT, "--cycles", "C4/l", "--policy", "always",
                 "--out", str(d / "me.npz")]) == 0
    assert main(["review", str(d / "me.npz"), "--subject", SUBJECT, "--out", str(d / "release")]) == 0
    assert main(["personalise", str(d / "m.npz"), "--subject", SUBJECT, "--cycles", "C4/r", "C4/l",
                 "--confirm-mode", "clinic", "--device", str(d / "dev.json")]) == 0
    assert main(["review", "--device", str(d / "dev.json"), "--subject", SUBJECT, "--out", str(d / "trial")]) == 0
    return d / "release", d / "trial"


class _Resources(HTMLParser):
    """Every attribute that would make a browser fetch something, and the SVG shapes."""

    def __init__(self) -> None:
        super().__init__()
        self.fetch: list[str] = []
        self.shapes: list[dict[str, str]] = []
        self.figure: str | None = None
        self.csp = ""

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        for key in ("src", "href", "srcset", "data", "poster", "action", "background"):
            if key in a:
                self.fetch.append(f"<{tag} {key}={a[key]}>")
        if tag == "link" or tag == "script" or tag == "iframe" or tag == "object" or tag == "embed":
            self.fetch.append(f"<{tag}>")
        if tag == "meta" and a.get("http-equiv", "").lower() == "content-security-policy":
            self.csp = a.get("content", "")
        if tag == "figure":
            self.figure = a.get("data-stride")
        if tag in ("polyline", "polygon") and "data-series" in a:
            self.shapes.append(dict(a, stride=self.figure))


def external_resources(text: str) -> list[str]:
    """What the page would load from outside itself (it must be nothing)."""
    p = _Resources()
    p.feed(text)
    css = re.findall(r"url\(|@import", text)
    return p.fetch + css + ([] if "default-src 'none'" in p.csp else ["no Content-Security-Policy default-src 'none'"])


def render(chromium: str, page) -> str:
    """The page's DOM after Chromium loaded it from disk, every host name unresolvable (no network)."""
    proc = subprocess.run([chromium, "--headless=new", "--no-sandbox", "--disable-gpu", "--no-first-run",
                           "--host-resolver-rules=MAP * ~NOTFOUND", "--dump-dom", page.resolve().as_uri()],
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0 and "<svg" in proc.stdout, proc.stderr[-2000:]
    return proc.stdout


@pytest.mark.parametrize("which", ["release", "trial"])
def test_the_page_loads_offline_and_its_figures_are_the_json(pages, which):
    chromium = tool_or_skip("chromium", "the review page is not rendered")
    folder = pages[0] if which == "release" else pages[1]
    text = (folder / "review.html").read_text()
    data = json.loads((folder / "review.json").read_text())
    assert external_resources(text) == []
    dom = render(chromium, folder / "review.html")
    assert external_resources(dom) == []
    p = _Resources()
    p.feed(dom)
    axis = data["axis"]
    assert {s["stride"] for s in p.shapes} == {f"{c}/{s}" for c, s in STRIDES} == {s["stride"] for s in data["strides"]}
    assert len(p.shapes) == len(STRIDES) * (len(SERIES) + 1)
    tol = 0.006 * (axis["top"] - axis["bottom"]) / 200  # two decimals in SVG units
    for shape in p.shapes:
        stride = next(s for s in data["strides"] if s["stride"] == shape["stride"])
        pts = [tuple(map(float, xy.split(","))) for xy in shape["points"].split()]
        if shape["data-series"] == "band":  # the ± delta band: high from left to right, then low back
            want = list(zip(range(101), stride["band_high"])) + list(reversed(list(zip(range(101), stride["band_low"]))))
        else:
            want = list(enumerate(stride["series"][shape["data-series"]]))
        assert len(pts) == len(want), shape["data-series"]
        for (x, y), (phase, value) in zip(pts, want):
            assert abs(x - svg_x(phase)) < 0.006 and abs(y - svg_y(value, axis)) < 0.006, (shape["stride"], phase)
            assert abs(value - (axis["top"] - (y - 12.0) * (axis["top"] - axis["bottom"]) / 200.0)) <= tol + 1e-9
    for field, value in data["identity"].items():  # the identity table is the JSON's
        assert f"<td>{field}</td><td>{value}</td>" in dom
    assert abs(data["delta"] - 0.12) < 1e-3 and f"{data['delta']:.3f} N·m/kg" in dom


def test_the_identities_name_what_is_signed(pages):
    release = json.loads((pages[0] / "review.json").read_text())
    trial = json.loads((pages[1] / "review.json").read_text())
    assert release["identity"]["security counter"] == 1 << 16 and len(release["identity"]["base identity"]) == 64
    assert [s["held_out"] for s in release["strides"]] == [True, False, True, True]  # adapted on C4/l
    assert trial["identity"]["trial security counter"] == 1 and trial["identity"]["trial image CRC"].startswith("0x")
    assert trial["identity"]["base identity"] == release["identity"]["base identity"]
    assert not any(s["held_out"] for s in trial["strides"][:2])  # the walk C4/r C4/l was fitted and judged


def test_the_check_finds_an_external_resource(pages):
    text = (pages[0] / "review.html").read_text()
    assert external_resources(text.replace("<h1>", '<img src="https://example.org/x.png"><h1>'))
    assert external_resources(text.replace("</style>", "body{background:url(x.png)}</style>"))
    assert external_resources(text.replace("default-src 'none'", "default-src *"))
