name: retry_arg
args:
  attempts: {default: 2}
root:
  retry:
    attempts: "{attempts}"
    child: {fail: {reason: "never works"}}
