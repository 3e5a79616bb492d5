"""Long work reports progress in a log file too (stderr not a terminal): one line per item."""

from funnels.behaviours.progress import progress_bar


def test_log_file_progress_is_one_line_per_finished_item(capsys):
    bar = progress_bar(3, "generating hard shirt tasks", "task", initial=1)
    for inst in (11, 12):
        bar.update(1)
        bar.set_postfix_str(f"instance {inst}")
    bar.close()
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 2
    assert lines[0].startswith("generating hard shirt tasks: 2/3 tasks, ")
    assert lines[1].startswith("generating hard shirt tasks: 3/3 tasks, ") and lines[1].endswith("instance 12")
    assert "\r" not in capsys.readouterr().err
