"""The llm's subcommands: parse and generate, in-process or through the running service."""

from __future__ import annotations

import json
from pathlib import Path

from ..common.contracts import Instruction


def language_for(args, config):
    """The in-process LanguageEngine, or the running llm service behind the same methods."""
    from .client import RemoteLanguage, local_language

    return RemoteLanguage(config.llm.target) if getattr(args, "through_stack", False) else local_language(config)


def parse(args, config) -> int:
    from google.protobuf.json_format import MessageToDict

    result = language_for(args, config).parse(
        Instruction(args.goal, tuple(args.step), tuple(args.scene_class)), args.parser
    )
    goal = MessageToDict(result.goal.to_proto(), always_print_fields_with_no_presence=True)
    print(json.dumps({"goal": goal, "template": result.template}, indent=2, default=str))
    return 0


def generate(args, config) -> int:
    from ..common.pb import llm_pb2

    req = llm_pb2.GenerateRequest(max_tokens=args.max_tokens, temperature=args.temperature, choices=args.choice)
    if args.system:
        req.messages.extend(
            [
                llm_pb2.ChatMessage(role="system", content=args.system),
                llm_pb2.ChatMessage(role="user", content=args.prompt),
            ]
        )
    else:
        req.prompt = args.prompt
    if args.json_schema:
        req.json_schema = Path(args.json_schema).read_text()
    print(language_for(args, config).generate(req).text)
    return 0
