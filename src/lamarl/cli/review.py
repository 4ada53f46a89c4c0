"""The human reviewer of ``lamarl generate --review human``: the terminal side of the pipeline's review."""

from __future__ import annotations

import typer
from rich.console import Console
from rich.syntax import Syntax

from lamarl.llm.pipeline import HumanDecision


class TerminalReviewer:
    """Shows the functions, the LLM's review and any problems; asks accept / reject / edit / repair."""

    def __call__(self, policy_source, reward_source, verdict, problems) -> HumanDecision:
        console = Console()
        console.rule("policy.py")
        console.print(Syntax(policy_source, "python", line_numbers=True))
        console.rule("reward.py")
        console.print(Syntax(reward_source, "python", line_numbers=True))
        console.rule("review")
        if verdict is not None:
            console.print(f"policy ok: {verdict.policy_ok}   reward ok: {verdict.reward_ok}")
            for f in verdict.findings():
                console.print(f"  - {f}")
        for p in problems:
            console.print(f"[red]problem[/red] {p}")
        action = typer.prompt("accept, reject, edit or repair?", default="accept").strip().lower()
        if action == "edit":
            policy = typer.edit(policy_source, extension=".py")
            reward = typer.edit(reward_source, extension=".py")
            return HumanDecision("edit", policy or policy_source, reward or reward_source)
        if action == "repair":
            return HumanDecision("repair", comment=typer.prompt("what should the model fix?", default=""))
        if action in ("accept", "reject"):
            return HumanDecision(action)  # type: ignore[arg-type]
        return HumanDecision("reject", comment=f"unknown answer {action!r}")
