"""An input: CSV lines on <ns>/inputs/<source>/csv, {"line": "t,joint_a,joint_b"} then {"line": "0.0,0.1,0.2"}."""
from daemon import hookimpl
from daemon.errors import BadRequest
from daemon.input import Input


class CsvLines(Input):
    name = "csv_lines"

    def __init__(self, context, robot: str, request: dict):
        super().__init__(context, robot, request)
        self.source, self.header = request.get("source") or "csv", None
        self.joints = set(context.robot(robot).joint_names)

    def topic(self) -> str:
        return f"{self.context.keys.ns}/inputs/{self.source}/csv"

    def parse(self, msg: dict) -> dict:
        cells = [c.strip() for c in str(msg.get("line", "")).split(",")]
        if cells[0] in ("t", "time"):
            unknown = sorted(set(cells[1:]) - self.joints)
            if unknown:
                raise BadRequest(f"line: robot {self.robot!r} has no joint(s) {unknown}")
            self.header = cells[1:]
            return {"header": self.header}
        if self.header is None or len(cells) != len(self.header) + 1:
            raise BadRequest("line: a row needs a header line 't,<joint>,...' first, and one cell per column")
        return {"t": float(cells[0]), "names": self.header, "p": [float(c) for c in cells[1:]]}

    def build(self, samples: list, meta: dict) -> dict:
        rows = [s for s in samples if "t" in s]
        if not rows:
            raise BadRequest("line: no data rows were recorded")
        rows = [s for s in rows if s["names"] == rows[-1]["names"]]      # the rows under the last header
        return {"t": [s["t"] for s in rows], "joint_names": rows[-1]["names"], "positions": [s["p"] for s in rows]}


@hookimpl
def register_inputs(register):
    register(CsvLines, name="csv_lines")
