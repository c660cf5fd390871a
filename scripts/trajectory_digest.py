# Runs scripts/dev/trajectory_digest.py, its output the same byte for byte: this path stays for the processes
# and the commands that name it.
__import__("runpy").run_path(__file__.rpartition("/")[0] + "/dev/trajectory_digest.py", run_name="__main__")
