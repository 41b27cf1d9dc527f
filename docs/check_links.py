"""Every relative link in README.md, BENCHMARKS.md, RELIABILITY.md and docs/*.md points at an existing file, and its
#anchor (if any) at a heading of that file (GitHub's slugs). Usage: python3 docs/check_links.py; exit 1 on a bad link."""
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def slug(heading: str) -> str:
    s = re.sub(r"[^\w\- ]", "", heading.strip().lower().replace("`", ""))
    return s.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    out, seen, fence = set(), {}, False
    for line in path.read_text().splitlines():
        if line.startswith("```"):
            fence = not fence
        m = None if fence else re.match(r"#{1,6} (.*)", line)
        if m:
            s = slug(m.group(1))
            n = seen.get(s, 0)
            seen[s] = n + 1
            out.add(s if n == 0 else f"{s}-{n}")
    return out


def main() -> int:
    files = [ROOT / "README.md", ROOT / "BENCHMARKS.md", ROOT / "RELIABILITY.md", *sorted((ROOT / "docs").glob("*.md"))]
    bad = 0
    for f in files:
        if not f.exists():
            continue
        text = re.sub(r"```.*?```", "", f.read_text(), flags=re.S)
        for target in LINK.findall(text):
            if re.match(r"[a-z]+:", target):
                continue  # http(s), mailto: not checked here
            file, _, anchor = target.partition("#")
            dest = (f.parent / file).resolve() if file else f
            if not dest.exists():
                print(f"{f.relative_to(ROOT)}: {target}: no such file")
                bad += 1
            elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
                print(f"{f.relative_to(ROOT)}: {target}: no heading #{anchor}")
                bad += 1
    print(f"{bad} bad link(s)")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
