"""Zenoh key expressions of the protocol, all in one place.

With namespace ``ns`` (default ``rlhf``), environment ``env`` and an answerer id ``aid``:

- ``{ns}/query/{env}/{type}/{aid}``: queryable of one answerer for one feedback type. Zenoh does not
  load-balance several queryables on one key, so each answerer has its own key and the asker picks
  one (found through liveliness and status).
- ``{ns}/feedback/{type}``: every answered query is published here as a ``FeedbackRecord``
  (subscribe to ``{ns}/feedback/*`` to see all labelled data of every environment).
- ``{ns}/alive/{env}/{aid}``: liveliness token, present while the answerer runs.
- ``{ns}/status/{env}/{aid}``: queryable returning an ``AnswererStatus``.
"""

from __future__ import annotations

from dataclasses import dataclass

from protocol.messages import FeedbackType, check_id

DEFAULT_NAMESPACE = "rlhf"


@dataclass(frozen=True)
class Keys:
    """Key expressions for one namespace.

    Args:
        namespace: a prefix separating deployments on one Zenoh network; chunks of
            ``[A-Za-z0-9_.:-]`` joined by ``/``.
    """

    namespace: str = DEFAULT_NAMESPACE

    def __post_init__(self) -> None:
        for chunk in self.namespace.split("/"):
            check_id("namespace", chunk)

    def query(self, env_id: str, feedback_type: FeedbackType, answerer: str) -> str:
        env, aid = check_id("env_id", env_id), check_id("answerer", answerer)
        return f"{self.namespace}/query/{env}/{feedback_type.value}/{aid}"

    def feedback(self, feedback_type: FeedbackType) -> str:
        return f"{self.namespace}/feedback/{feedback_type.value}"

    def all_feedback(self) -> str:
        return f"{self.namespace}/feedback/*"

    def alive(self, env_id: str, answerer: str) -> str:
        return f"{self.namespace}/alive/{check_id('env_id', env_id)}/{check_id('answerer', answerer)}"

    def all_alive(self, env_id: str) -> str:
        return f"{self.namespace}/alive/{check_id('env_id', env_id)}/*"

    def status(self, env_id: str, answerer: str) -> str:
        return f"{self.namespace}/status/{check_id('env_id', env_id)}/{check_id('answerer', answerer)}"

    def answerer_of(self, key: str) -> str:
        """The answerer id at the end of an ``alive``, ``status`` or ``query`` key."""
        return key.rsplit("/", 1)[-1]
