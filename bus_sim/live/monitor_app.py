"""``bess-hil monitor``'s terminal UI, drawn with ``textual``.

Status lines (the bus or log, frames, bus load, drops by reason, every node's NMT state), then
one table row per message and node (:mod:`bus_sim.live.monitor_model`), redrawn twice a
second from the model the source feeds. Keys: ``/`` filter (words that must all appear in
the row's message, node, states or drop reasons, each as a word or its start: ``Est``,
``3``, ``bad_crc``; Enter applies, Escape clears), ``p`` pause (the drawing
stops, the counting goes on), ``s`` sort (frame id, node, rate, drops), ``q`` quit.
"""

from __future__ import annotations

from typing import Any

from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.widgets import DataTable, Footer, Input, Static

from bus_sim.live.monitor_model import cells, columns, status_lines
from bus_sim.live.monitor_source import Source, source_status

#: The orders ``s`` cycles through.
SORTS = ("id", "node", "rate", "drops")
#: Seconds between two redraws.
REDRAW_S = 0.5


class MonitorApp(App):
    """The monitor (see the module docstring)."""

    TITLE = "bess-hil monitor"
    CSS = """
    #status { height: auto; padding: 0 1; }
    #filter { display: none; }
    #filter.shown { display: block; }
    DataTable { height: 1fr; }
    """
    BINDINGS = [
        Binding("q", "quit", "Quit"),
        Binding("p", "pause", "Pause"),
        Binding("s", "sort", "Sort"),
        Binding("slash", "filter", "Filter"),
        Binding("escape", "clear_filter", "Clear filter", show=False),
    ]

    def __init__(self, source: Source, where: str) -> None:
        super().__init__()
        self.source = source
        self.where = where
        self.paused = False
        self.sort = SORTS[0]
        self.text_filter = ""
        self.secoc = source.model.secoc is not None
        self._lines: list[str] = []

    def compose(self) -> ComposeResult:
        yield Static(id="status")
        yield Input(
            placeholder="filter: words every row shown has (Est 3, bad_crc)",
            id="filter",
            disabled=True,  # (hidden: no focus, no keys)
        )
        yield DataTable(id="table", zebra_stripes=True, cursor_type="row")
        yield Footer()

    def on_mount(self) -> None:
        table = self.query_one(DataTable)
        table.add_columns(*columns(self.secoc))
        table.focus()  # (not the hidden filter box: keys are the app's)
        self.set_interval(REDRAW_S, self.redraw)
        self.redraw()

    def redraw(self) -> None:
        if self.paused:
            return
        source = self.source
        with source.lock:
            now = source.now()
            model = source.model
            rows = [cells(r, rate, self.secoc) for r, rate in model.table(now, self.sort,
                                                                          self.text_filter)]  # fmt: skip
            lines = status_lines(model, now, source_status(source))
        self._lines = lines
        self._show_status()
        table = self.query_one(DataTable)
        table.clear()
        for row in rows:
            table.add_row(*row)

    # -- keys -----------------------------------------------------------------------------------

    def _show_status(self) -> None:
        shown = f"sort: {self.sort}"
        if self.text_filter:
            shown += f" | filter: {self.text_filter}"
        if self.paused:
            shown += " | paused (p: go on)"
        self.query_one("#status", Static).update("\n".join([*self._lines, shown]))

    def action_pause(self) -> None:
        self.paused = not self.paused
        self._show_status()
        if not self.paused:
            self.redraw()

    def action_sort(self) -> None:
        self.sort = SORTS[(SORTS.index(self.sort) + 1) % len(SORTS)]
        self.redraw()

    def action_filter(self) -> None:
        box = self.query_one("#filter", Input)
        box.disabled = False
        box.add_class("shown")
        box.value = self.text_filter
        box.focus()

    def action_clear_filter(self) -> None:
        box = self.query_one("#filter", Input)
        box.remove_class("shown")
        box.disabled = True
        self.text_filter = ""
        self.query_one(DataTable).focus()
        self.redraw()

    def on_input_submitted(self, event: Input.Submitted) -> None:
        self.text_filter = event.value.strip()
        event.input.remove_class("shown")
        event.input.disabled = True
        self.query_one(DataTable).focus()
        self.redraw()


def run_app(source: Source, where: str) -> Any:
    return MonitorApp(source, where).run()
