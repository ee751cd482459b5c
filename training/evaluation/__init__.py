"""The paper's evaluation: episodes, protocol, reports, paired statistics."""
