"""drlab's framework: the render core (`render`), geometry (`geometry`), face models (`faces`),
image files (`imaging`), the experiment infrastructure (`lab`), the command line (`cli`) and the
generic benches (`bench`). Nothing here is specific to one method (see `drlab.runs`).

Import `drlab.framework.render.backend` (or anything that renders) before `drjit`/`mitsuba`: it
selects the Mitsuba variant and points Dr.Jit at a working libLLVM first.
"""
