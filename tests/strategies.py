"""Hypothesis strategies for protocol messages, drawn in raw wire units so round trips are exact."""

from __future__ import annotations

import enum

from hypothesis import strategies as st

from firmware_protocol import MESSAGES, FieldSpec, Message


def raw_value(spec: FieldSpec) -> st.SearchStrategy[int]:
    if spec.enum is None:
        return st.integers(*spec.raw_range)
    members = [int(m) for m in spec.enum]
    if issubclass(spec.enum, enum.IntFlag):
        return st.lists(st.sampled_from(members), unique=True).map(sum)
    return st.sampled_from(members)


def message_of(cls: type[Message]) -> st.SearchStrategy[Message]:
    return st.fixed_dictionaries({s.name: raw_value(s) for s in cls.FIELDS}).map(
        lambda raw: cls.from_raw(**raw)
    )


any_message: st.SearchStrategy[Message] = st.one_of([message_of(cls) for cls in MESSAGES])
