"""Tables and summaries for people: plain rows the CLI renders with rich."""
