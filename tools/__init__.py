"""The `hmw` command and what it composes: flights, analyses, studies."""
