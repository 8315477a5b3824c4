"""Griffe extensions for the API reference (mkdocs.yml, mkdocstrings' ``extensions``).

- `NamespaceSubpackages`: jaxctc's private folders ``_batch``, ``_method`` and ``_numerics`` have
  no ``__init__.py`` (implicit namespace packages inside the regular package ``jaxctc``); Python
  imports them, griffe skips them, so the public names that are aliases into them
  (``jaxctc.TaskSet`` -> ``jaxctc._batch.tasks.TaskSet``) would not resolve.  This loads them.
- prose "Returns:" sections: jaxctc writes ``Returns:`` as prose ("`Trajectory` on the control
  grid: q, qd ..."); griffe's Google parser would take the text before the first colon as the
  returned type.  Such a line is kept whole as the description (the type then comes from the
  return annotation); a real type ("tuple[Array, Array]: ...") is still read as one.
- `HashColonComments`: a ``#:`` comment block right above a module-level constant is that
  constant's docstring (jaxctc documents ``COMPILER_OPTIONS``, ``DEFAULT_SETTLE_TOL``,
  ``ERROR_FLOOR`` ... that way, as Sphinx reads them).
"""

from __future__ import annotations

import pathlib
import re

import griffe


def _is_prose(text: str) -> bool:
    """True for "`Trajectory` on the control grid", False for "tuple[Array, Array]" / "float"."""
    while True:
        shorter = re.sub(r"\[[^\[\]]*\]", "", text)
        if shorter == text:
            break
        text = shorter
    text = text.strip().lstrip("(").rstrip(")")
    return "`" in text or " " in text or not text


def _patch_google_returns() -> None:
    try:
        from griffe._internal.docstrings import google
    except ImportError:  # another griffe layout: leave its parser as it is
        return
    original = getattr(google, "_get_name_annotation_description", None)
    if original is None or getattr(original, "_jaxctc_prose", False):
        return

    def get(docstring, line_number, lines, *, named=True, warnings=True):
        if not named and lines and ":" in lines[0] and _is_prose(lines[0].split(":", 1)[0]):
            return None, None, "\n".join([lines[0].lstrip(), *lines[1:]]).rstrip("\n")
        return original(docstring, line_number, lines, named=named, warnings=warnings)

    get._jaxctc_prose = True
    google._get_name_annotation_description = get

    def read_raises(lines, docstring, *, offset, warnings=True, **options):
        block, new_offset = google._read_block_items(lines, docstring, offset=offset, warnings=warnings, **options)
        items = []
        for _, item in block:
            head = item[0]
            if ":" in head and not _is_prose(head.split(":", 1)[0]):
                name, rest = head.split(":", 1)
                annotation = google.parse_docstring_annotation(name, docstring)
                description = "\n".join([rest.lstrip(), *item[1:]]).rstrip("\n")
            else:  # "ValueError naming the argument ...": the whole item is the description
                annotation, description = "", "\n".join(item).rstrip("\n")
            items.append(google.DocstringRaise(annotation=annotation, description=description))
        return google.DocstringSectionRaises(items), new_offset

    google._section_reader[google.DocstringSectionKind.raises] = read_raises

    def read_attributes(lines, docstring, *, offset, warnings=True, **options):
        """As griffe's, but "q0, qd0: ..." is one row named "q0, qd0" (griffe reads "qd0" as the
        type of "q0,"), and a row's type is its own (griffe carries the last one over)."""
        block, new_offset = google._read_block_items(lines, docstring, offset=offset, warnings=warnings, **options)
        items = []
        for _, item in block:
            if ":" not in item[0]:
                continue
            head, rest = item[0].split(":", 1)
            m = re.fullmatch(r"\s*(\w+(?:\s*,\s*\w+)*)\s*(?:\((.*)\))?\s*", head)
            if m is None:
                continue
            name, annotation = m.group(1), m.group(2)
            if annotation:
                annotation = google.parse_docstring_annotation(annotation.removesuffix(", optional"), docstring)
            elif "," not in name:
                try:
                    annotation = docstring.parent[name].annotation
                except (AttributeError, KeyError, TypeError):
                    annotation = None
            description = "\n".join([rest.lstrip(), *item[1:]]).rstrip("\n")
            items.append(google.DocstringAttribute(name=name, annotation=annotation or None, description=description))
        return google.DocstringSectionAttributes(items), new_offset

    google._section_reader[google.DocstringSectionKind.attributes] = read_attributes
    read_parameters = google._section_reader[google.DocstringSectionKind.parameters]

    def read_parameters_grouped(lines, docstring, *, offset, **options):
        """As griffe's; a row documenting several parameters ("alpha, beta: ...") gets their
        defaults from the signature (griffe finds no parameter of that name: "required")."""
        section, new_offset = read_parameters(lines, docstring, offset=offset, **options)
        try:
            signature = docstring.parent.parameters
        except AttributeError:
            return section, new_offset
        for item in section.value if section is not None else ():
            names = [n.strip() for n in item.name.split(",")]
            if len(names) < 2 or not all(n in signature for n in names):
                continue
            defaults = [signature[n].default for n in names]
            if all(d is not None for d in defaults):
                item.value = ", ".join(str(d) for d in defaults)
            annotations = {str(signature[n].annotation) for n in names}
            if item.annotation is None and len(annotations) == 1 and signature[names[0]].annotation is not None:
                item.annotation = signature[names[0]].annotation
        return section, new_offset

    google._section_reader[google.DocstringSectionKind.parameters] = read_parameters_grouped
    # "Fields:" (jaxctc's dataclasses) is an attributes section: one row per field
    google._section_kind.setdefault("fields", google.DocstringSectionKind.attributes)


_patch_google_returns()


class NamespaceSubpackages(griffe.Extension):
    def on_package(self, *, pkg, loader, **kwargs) -> None:
        if not isinstance(pkg.filepath, pathlib.Path) or pkg.filepath.name != "__init__.py":
            return
        for folder in sorted(p for p in pkg.filepath.parent.iterdir() if p.is_dir()):
            if (folder / "__init__.py").exists() or folder.name in pkg.members or not folder.name.isidentifier():
                continue
            files = sorted(folder.glob("*.py"))
            if not files:
                continue
            sub = griffe.Module(folder.name, filepath=[folder], parent=pkg)
            pkg.set_member(folder.name, sub)
            for path in files:
                mod = loader._load_module(path.stem, path, submodules=False, parent=sub)
                sub.set_member(path.stem, mod)


class HashColonComments(griffe.Extension):
    def on_attribute_instance(self, *, node, attr, agent, **kwargs) -> None:
        if attr.docstring is not None:
            return
        try:
            lines = attr.lines_collection[attr.filepath]
        except (KeyError, TypeError):
            return
        if not lines or not attr.lineno:
            return
        i, block = attr.lineno - 2, []
        while i >= 0 and lines[i].lstrip().startswith("#:"):
            block.insert(0, lines[i].lstrip()[2:].strip())
            i -= 1
        if block:
            attr.docstring = griffe.Docstring("\n".join(block), lineno=i + 2, endlineno=attr.lineno - 1,
                                              parent=attr)
