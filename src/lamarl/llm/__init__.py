"""LLM-aided function generation: prompts from versioned parts, a provider-agnostic client with logging,
caching and replay, the four-stage pipeline with its repair loop, and the behavioural judge.

Data flow: :mod:`tasks` (what the task is) -> :mod:`prompts` (what the model is asked) -> :mod:`client`
(how it is asked, logged and replayed) -> :mod:`parse` (what the reply holds) -> :mod:`pipeline` (stages,
checks, repairs, bundle) -> :mod:`judge` (is the bundle behaviourally the paper's?).
"""

from lamarl.llm.client import (
    Budget,
    ChatReply,
    ChatRequest,
    LLMClient,
    LLMError,
    OpenAICompatibleClient,
    RecordingClient,
    RetryPolicy,
    ScriptedClient,
)
from lamarl.llm.tasks import TASKS, TaskDefinition, get_task

__all__ = [
    "Budget",
    "ChatReply",
    "ChatRequest",
    "LLMClient",
    "LLMError",
    "OpenAICompatibleClient",
    "RecordingClient",
    "RetryPolicy",
    "ScriptedClient",
    "TASKS",
    "TaskDefinition",
    "get_task",
]
