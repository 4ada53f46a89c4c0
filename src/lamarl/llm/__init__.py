"""LLM-aided function generation: prompts from versioned parts, a provider-agnostic client with logging,
caching and replay, and the four-stage pipeline with its repair loop.

Data flow: :mod:`tasks` (what the task is) -> :mod:`prompts` (what the model is asked) -> :mod:`client`
(how it is asked) -> :mod:`recording` (logged, cached, replayed, budgeted) -> :mod:`parse` and :mod:`replies` (what the reply holds) -> :mod:`pipeline` (stages,
checks, repairs, bundle). Whether a bundle is behaviourally the paper's is judged beside the bundles,
in :mod:`lamarl.functions.judge`, which holds no LLM code.
"""

from lamarl.llm.client import (
    ChatReply,
    ChatRequest,
    LLMClient,
    LLMError,
    OpenAICompatibleClient,
    RetryPolicy,
    ScriptedClient,
)
from lamarl.llm.recording import Budget, RecordingClient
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
