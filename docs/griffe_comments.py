"""A griffe extension: a field's trailing comment is its documentation.

The library documents pytree fields the way its source reads best, with a comment on the
field's line (`mass: jax.Array  # (3, 6) kg, kg m^2`). griffe reads only docstrings, so
this extension gives every class or module attribute without a docstring the text of its
trailing comment: the API reference then shows each field's shape and units.
"""

import ast

import griffe


class TrailingComments(griffe.Extension):
    def on_attribute_instance(self, *, node, attr, agent, **kwargs):
        if attr.docstring is not None or not isinstance(node, ast.AST):
            return
        code = getattr(agent, "code", None)  # the visitor holds the module's source
        if not code or attr.lineno is None:
            return
        line = code.splitlines()[attr.lineno - 1]
        if "#" not in line:
            return
        comment = line.split("#", 1)[1].strip()
        if comment and not comment.startswith(("noqa", "type:")):
            attr.docstring = griffe.Docstring(comment, lineno=attr.lineno, parent=attr)
