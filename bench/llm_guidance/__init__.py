"""LLM-generated guidance functions: the paper's two-stage text-to-guidance pipeline.

    python -m bench.llm_guidance --task door_open30 --instruction "open the door to 30 degrees" \
        [--backend openai|replay] [--base-url URL] [--api-key KEY] [--model NAME] [--replay FILE_OR_DIR]
        [--max-rounds 4] [--timeout S] [--validate-timeout S] [--out FILE] [--print-prompt]

Stage 1 (``prompt``): the task prompt, from ``methods/guidance/prompt_template.md`` (six parts: function purpose,
two-phase guidance structure, environment description, function prototype, task instruction, few-shot hints);
the environment description is generated from the task's named state layout and planning problem.
Stage 2 (``loop``): ask the model (``client``: any OpenAI-compatible chat endpoint, or recorded replies), extract
the code, validate it (``validate``: the allow-list of ``methods.guidance.static_check`` with the no-in-place
rules, then a sandboxed dummy-batch run under a time limit), feed every failure back, log every round. The
validated file (default ``results/llm_guides/<task>.py``, what table 4's LLM column runs) records its prompt,
model, rounds and validation report. See docs/llm_guidance.md.
"""
from bench.llm_guidance.client import BackendError, ChatReply, OpenAIChat, ReplayBackend, extract_code
from bench.llm_guidance.loop import GenerationResult, feedback_message, generate, side_paths
from bench.llm_guidance.prompt import PARTS, Prompt, build_prompt, environment_description
from bench.llm_guidance.validate import ValidationReport, Validator

__all__ = [
    "BackendError", "ChatReply", "GenerationResult", "OpenAIChat", "PARTS", "Prompt", "ReplayBackend",
    "ValidationReport", "Validator", "build_prompt", "environment_description", "extract_code",
    "feedback_message", "generate", "side_paths",
]
