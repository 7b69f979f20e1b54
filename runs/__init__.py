"""Reference experiments (one module per experiment) and their configs (`runs/configs/*.yaml`)."""
