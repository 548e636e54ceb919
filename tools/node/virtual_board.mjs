// A virtual MicroPython board for flashing tests: the real MicroPython (WebAssembly build) behind the
// REPL byte protocol that mpremote speaks, on a TCP socket (`mpremote connect socket://127.0.0.1:PORT`).
//
// Usage: node virtual_board.mjs [--host 127.0.0.1] [--port 0] [--heap BYTES]
// Prints "listening HOST:PORT" on stdout once it accepts connections. One client at a time; the
// interpreter and its in-memory filesystem outlive connections, as a board outlives a USB cable.
//
// What it speaks (as MicroPython's pyexec.c does on a board):
//   friendly REPL: single lines, echoed; Ctrl-A raw REPL, Ctrl-B banner, Ctrl-C clear line, Ctrl-D soft reset
//   raw REPL: "raw REPL; CTRL-B to exit\r\n>", code + Ctrl-D -> "OK" stdout 0x04 stderr 0x04 ">";
//             Ctrl-D on an empty buffer soft-resets; raw-paste (Ctrl-E A Ctrl-A) is refused with "R\x00",
//             so clients fall back to plain raw mode.
// Soft reset builds a fresh interpreter and carries the filesystem over. main.py is not run after a
// reset: there is no hardware behind this board, and a firmware loop would never return.
import net from "node:net";
import { loadMicroPython } from "@micropython/micropython-webassembly-pyscript";

const CTRL_A = 0x01, CTRL_B = 0x02, CTRL_C = 0x03, CTRL_D = 0x04, CTRL_E = 0x05;
const RAW_BANNER = "raw REPL; CTRL-B to exit\r\n";
const BANNER = "MicroPython v1.27.0 on virtual-board; WebAssembly with assistloc virtual_board\r\n" +
  "Type \"help()\" for more information.\r\n";
// The WebAssembly build raises Emscripten errno values; a board reports MicroPython's (POSIX) ones,
// and clients such as mpremote parse "OSError: [Errno N] NAME".
const ERRNO = {
  2: [13, "EACCES"], 8: [9, "EBADF"], 20: [17, "EEXIST"], 28: [22, "EINVAL"], 31: [21, "EISDIR"],
  44: [2, "ENOENT"], 51: [28, "ENOSPC"], 54: [20, "ENOTDIR"], 55: [39, "ENOTEMPTY"],
};
// Directories the interpreter creates itself; everything else is the user's and survives a reset.
const SYSTEM_DIRS = new Set(["dev", "proc", "tmp", "home"]);

const args = process.argv.slice(2);
let host = "127.0.0.1";
let port = 0;
let heap = 4 * 1024 * 1024;
for (let i = 0; i < args.length; i++) {
  if (args[i] === "--host") host = args[++i];
  else if (args[i] === "--port") port = parseInt(args[++i], 10);
  else if (args[i] === "--heap") heap = parseInt(args[++i], 10);
  else {
    console.error("usage: virtual_board.mjs [--host H] [--port N] [--heap BYTES]");
    process.exit(2);
  }
}

let captured = [];
async function newInterpreter() {
  return loadMicroPython({
    heapsize: heap,
    linebuffer: false,
    stdout: (bytes) => captured.push(Buffer.from(bytes)),
    stderr: (bytes) => captured.push(Buffer.from(bytes)),
  });
}

function copyUserFiles(from, to, dir) {
  for (const name of from.FS.readdir(dir)) {
    if (name === "." || name === ".." || (dir === "/" && SYSTEM_DIRS.has(name))) continue;
    const p = (dir === "/" ? "" : dir) + "/" + name;
    if (from.FS.isDir(from.FS.stat(p).mode)) {
      try { to.FS.mkdir(p); } catch (e) { /* already there */ }
      copyUserFiles(from, to, p);
    } else {
      to.FS.writeFile(p, from.FS.readFile(p));
    }
  }
}

function boardTraceback(message) {
  const text = message.replace(/OSError: (\d+)\n/g, (m, n) => {
    const e = ERRNO[n];
    return e ? `OSError: [Errno ${e[0]}] ${e[1]}\n` : m;
  });
  return text.replace(/\r?\n/g, "\r\n");
}

let mp = await newInterpreter();
mp.runPython("import sys\nif '/lib' not in sys.path: sys.path.append('/lib')\n");

/** Run code in __main__; return [stdout bytes, stderr text] as a board's raw REPL reports them. */
function execute(code, mode) {
  captured = [];
  let err = "";
  try {
    if (mode === "single") {
      // A friendly-REPL line: expression values are printed, as at the ">>>" prompt.
      mp.globals.set("_vb_line", code);
      mp.runPython("exec(compile(_vb_line, '<stdin>', 'single'))");
    } else {
      mp.runPython(code);
    }
  } catch (e) {
    err = boardTraceback(String(e && e.message ? e.message : e));
  }
  const out = Buffer.concat(captured);
  captured = [];
  return [out, err];
}

async function softReset() {
  const old = mp;
  mp = await newInterpreter();
  copyUserFiles(old, mp, "/");
  mp.runPython("import sys\nif '/lib' not in sys.path: sys.path.append('/lib')\n");
  captured = [];
}

/** The REPL state machine; its mode and input buffer belong to the board, not to one connection. */
class Repl {
  constructor() {
    this.sock = null;
    this.raw = false;
    this.line = [];
    this.queue = Promise.resolve();
  }

  write(data) {
    if (this.sock && !this.sock.destroyed) this.sock.write(data);
  }

  feed(chunk) {
    // Bytes are handled strictly in order; a soft reset is asynchronous, so chain on a promise.
    this.queue = this.queue.then(async () => {
      for (const b of chunk) await (this.raw ? this.rawByte(b) : this.friendlyByte(b));
    }).catch((e) => console.error("virtual board:", e));
  }

  async rawByte(b) {
    if (b === CTRL_A) {
      if (this.line.length === 2 && this.line[0] === CTRL_E && this.line[1] === 0x41) {
        this.write("R\x00"); // raw-paste understood but not supported
      } else {
        this.write(RAW_BANNER + ">");
      }
      this.line = [];
    } else if (b === CTRL_B) {
      this.raw = false;
      this.line = [];
      this.write("\r\n" + BANNER + ">>> ");
    } else if (b === CTRL_C) {
      this.line = [];
    } else if (b === CTRL_D) {
      if (this.line.length === 0) {
        this.write("OK\r\n");
        await softReset();
        this.write("MPY: soft reboot\r\n" + RAW_BANNER + ">");
        return;
      }
      const code = Buffer.from(this.line).toString("utf8");
      this.line = [];
      this.write("OK");
      const [out, err] = execute(code, "exec");
      this.write(Buffer.concat([out, Buffer.from([CTRL_D]), Buffer.from(err), Buffer.from([CTRL_D, 0x3e])]));
    } else {
      this.line.push(b);
    }
  }

  async friendlyByte(b) {
    if (b === CTRL_A) {
      this.raw = true;
      this.line = [];
      this.write("\r\n" + RAW_BANNER + ">");
    } else if (b === CTRL_B) {
      this.line = [];
      this.write("\r\n" + BANNER + ">>> ");
    } else if (b === CTRL_C) {
      this.line = [];
      this.write("\r\n>>> ");
    } else if (b === CTRL_D) {
      if (this.line.length === 0) {
        this.write("\r\n");
        await softReset();
        this.write("MPY: soft reboot\r\n" + BANNER + ">>> ");
      }
    } else if (b === 0x0d) {
      const code = Buffer.from(this.line).toString("utf8");
      this.line = [];
      this.write("\r\n");
      if (code.trim()) {
        const [out, err] = execute(code, "single");
        this.write(Buffer.concat([Buffer.from(out.toString("latin1").replace(/\r?\n/g, "\r\n"), "latin1"),
          Buffer.from(err)]));
      }
      this.write(">>> ");
    } else if (b === 0x08 || b === 0x7f) {
      if (this.line.length) {
        this.line.pop();
        this.write("\b \b");
      }
    } else if (b >= 0x20 || b === 0x09) {
      this.line.push(b);
      this.write(Buffer.from([b]));
    }
  }
}

const repl = new Repl();
const server = net.createServer((sock) => {
  if (repl.sock) {
    // Like a serial port held by another program: the second opener gets nothing.
    sock.destroy();
    return;
  }
  sock.setNoDelay(true);
  repl.sock = sock;
  sock.on("data", (chunk) => repl.feed(chunk));
  const done = () => { if (repl.sock === sock) repl.sock = null; };
  sock.on("close", done);
  sock.on("error", done);
});
server.listen(port, host, () => {
  const a = server.address();
  process.stdout.write(`listening ${a.address}:${a.port}\n`);
});
for (const sig of ["SIGTERM", "SIGINT"]) process.on(sig, () => process.exit(0));
