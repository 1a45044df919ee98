"""Command-line options whose values include the installed plugins' learners and backends.

The plugins (entry points, `learners.plugins` and `drivers.plugins`) are read only when they
are needed: a built-in learner name is accepted without reading them; an unknown one, a help
page and a listing read them. So a broken plugin breaks only what names it.
"""

from __future__ import annotations

from typing import Any, Callable

import click


class LearnerChoice(click.Choice):
    """`click.Choice` over every learner (`learners.available_learners`), read when first
    needed. A plugin's learner that cannot be used fails with the plugin's own message (its
    entry point, distribution and what to do), not as an unknown name."""

    def __init__(self) -> None:
        # not click.Choice.__init__, which would assign `choices`: here they are computed
        self.case_sensitive = True

    @property
    def choices(self) -> tuple[str, ...]:
        from learners import available_learners
        return tuple(available_learners())

    def convert(self, value: Any, param, ctx) -> Any:
        from learners import LEARNERS, LearnerConfigError, learner_class
        from learners.plugins import find
        if value in LEARNERS:  # no plugin is read for a built-in name
            return value
        if isinstance(value, str) and find(value) is not None:
            try:
                learner_class(value)
            except LearnerConfigError as exc:
                self.fail(str(exc), param=param, ctx=ctx)
            return value
        return super().convert(value, param, ctx)


class LazyHelpOption(click.Option):
    """A `click.Option` whose help text is made when the help is shown (`help_text()`), so
    that it can list the installed plugins without reading them on every run."""

    def __init__(self, *args, help_text: Callable[[], str], **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._help_text = help_text

    def get_help_record(self, ctx):
        self.help = self._help_text()
        return super().get_help_record(ctx)


def plugin_backends_text() -> str:
    """'; installed plugins: a, b' for the usable plugin backends, '' when there are none."""
    from drivers.backends import plugin_backends
    names = sorted(plugin_backends())
    return f"; installed plugins: {', '.join(names)}" if names else ""
