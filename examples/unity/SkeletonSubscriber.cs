// SkeletonSubscriber: drives joint transforms from edge's corrected SKEL/1 stream.
//
// MQTT client: Eclipse Paho M2Mqtt 4.3 (namespace uPLibrary.Networking.M2Mqtt; NuGet "M2Mqtt",
// or the dll/sources bundled with M2MqttUnity). See README.md beside this file.
//
// One message on skeleton/corrected/<sensor> is one frame (docs/wire-format.md):
//
//   SKEL/1 seq=<int> t=<seconds>[ key=value ...]
//   body <id>                          (or: body <id> lost)
//   <JointName> <x> <y> <z> <state>    (metres, Kinect camera space; state T I F E, or N)
//
// Kinect camera space is right-handed: +x the sensor's left, +y up, +z away from the sensor.
// Unity is left-handed; with the sensor at this GameObject looking along its +z:
// unity = (-x, y, z). SKEL/1 carries positions only, so only localPosition is driven.

using System;
using System.Collections.Generic;
using System.Globalization;
using System.Text;
using UnityEngine;
using uPLibrary.Networking.M2Mqtt;
using uPLibrary.Networking.M2Mqtt.Messages;

public class SkeletonSubscriber : MonoBehaviour
{
    // The kinect_v2 joints in wire order (edge/core/topologies/kinect_v2.toml; also in edge/info).
    public static readonly string[] JointNames = {
        "SpineBase", "SpineMid", "Neck", "Head",
        "ShoulderLeft", "ElbowLeft", "WristLeft", "HandLeft",
        "ShoulderRight", "ElbowRight", "WristRight", "HandRight",
        "HipLeft", "KneeLeft", "AnkleLeft", "FootLeft",
        "HipRight", "KneeRight", "AnkleRight", "FootRight",
        "SpineShoulder", "HandTipLeft", "ThumbLeft", "HandTipRight", "ThumbRight",
    };

    [Header("Broker (the edge appliance)")]
    public string host = "edge.local";
    public int port = 1883;
    [Tooltip("Sensor name: the topic is skeleton/corrected/<sensor>.")]
    public string sensor = "kinect";

    [Header("Body")]
    [Tooltip("Body id to follow; empty follows the first tracked body of each frame.")]
    public string bodyId = "";
    [Tooltip("25 transforms in JointNames order; left empty, small spheres are created.")]
    public Transform[] joints = new Transform[0];
    [Tooltip("Colour created spheres by joint state (tracked white, fitted blue, ...).")]
    public bool colourByState = true;

    public int FramesReceived { get; private set; }
    public string FollowedBody { get; private set; } = "";

    static readonly Dictionary<string, int> Index = BuildIndex();
    static readonly Dictionary<char, Color> StateColour = new Dictionary<char, Color> {
        { 'T', Color.white }, { 'I', new Color(0.55f, 0.58f, 0.63f) },
        { 'F', new Color(0.23f, 0.51f, 0.96f) }, { 'E', new Color(0.94f, 0.27f, 0.27f) },
    };

    MqttClient client;
    readonly object gate = new object();
    string latest;          // newest payload, written on M2Mqtt's thread
    readonly Vector3[] position = new Vector3[JointNames.Length];
    readonly char[] state = new char[JointNames.Length];
    Renderer[] renderers;

    static Dictionary<string, int> BuildIndex()
    {
        var index = new Dictionary<string, int>();
        for (int j = 0; j < JointNames.Length; j++) index[JointNames[j]] = j;
        return index;
    }

    void Start()
    {
        if (joints.Length == 0) CreateSpheres();
        if (joints.Length != JointNames.Length)
        {
            Debug.LogError($"SkeletonSubscriber: {joints.Length} joint transforms, need {JointNames.Length}");
            enabled = false;
            return;
        }
        renderers = new Renderer[joints.Length];
        for (int j = 0; j < joints.Length; j++) renderers[j] = joints[j].GetComponent<Renderer>();

        try
        {
            client = new MqttClient(host, port, false, null, null, MqttSslProtocols.None);
            client.MqttMsgPublishReceived += OnMessage;
            client.Connect("unity-" + Guid.NewGuid().ToString("N").Substring(0, 8));
            client.Subscribe(new[] { "skeleton/corrected/" + sensor },
                             new[] { MqttMsgBase.QOS_LEVEL_AT_MOST_ONCE });
        }
        catch (Exception e)
        {
            Debug.LogError($"SkeletonSubscriber: cannot reach {host}:{port}: {e.Message}");
        }
    }

    // M2Mqtt's receive thread: keep only the newest frame; Unity objects are touched in Update.
    void OnMessage(object sender, MqttMsgPublishEventArgs e)
    {
        string text = Encoding.ASCII.GetString(e.Message);
        lock (gate) latest = text;
    }

    void Update()
    {
        string text;
        lock (gate) { text = latest; latest = null; }
        if (text == null || !Parse(text)) return;
        FramesReceived++;
        for (int j = 0; j < joints.Length; j++)
        {
            bool tracked = state[j] != 'N';
            joints[j].gameObject.SetActive(tracked);
            if (!tracked) continue;
            joints[j].localPosition = position[j];
            if (colourByState && renderers[j] != null && StateColour.TryGetValue(state[j], out var c))
                renderers[j].material.color = c;
        }
    }

    // Fill position/state from the followed body of one frame; false if it has none.
    bool Parse(string text)
    {
        string[] lines = text.Split('\n');
        if (!lines[0].StartsWith("SKEL/1 ")) return false;
        if (lines[0].Contains(" topo=") && !lines[0].Contains(" topo=kinect_v2")) return false;
        bool inBody = false, found = false;
        for (int k = 1; k < lines.Length; k++)
        {
            string[] w = lines[k].Trim().Split(' ');
            if (w[0] == "body")
            {
                if (found) break;  // the followed body is complete
                bool lost = w.Length > 2 && w[2] == "lost";
                inBody = !lost && w.Length > 1 && (bodyId.Length == 0 || w[1] == bodyId);
                if (inBody)
                {
                    found = true;
                    FollowedBody = w[1];
                    for (int j = 0; j < state.Length; j++) state[j] = 'N';  // omitted: N
                }
                continue;
            }
            if (!inBody || w.Length != 5 || !Index.TryGetValue(w[0], out int i)) continue;
            float x = float.Parse(w[1], CultureInfo.InvariantCulture);
            float y = float.Parse(w[2], CultureInfo.InvariantCulture);
            float z = float.Parse(w[3], CultureInfo.InvariantCulture);
            position[i] = new Vector3(-x, y, z);  // Kinect (right-handed) → Unity (left-handed)
            char s = w[4][0];
            state[i] = s == '2' ? 'T' : s == '1' ? 'I' : s == '0' ? 'N' : s;  // raw codes too
        }
        return found;
    }

    void CreateSpheres()
    {
        joints = new Transform[JointNames.Length];
        for (int j = 0; j < JointNames.Length; j++)
        {
            var sphere = GameObject.CreatePrimitive(PrimitiveType.Sphere);
            sphere.name = JointNames[j];
            sphere.transform.SetParent(transform, false);
            sphere.transform.localScale = Vector3.one * 0.06f;
            Destroy(sphere.GetComponent<Collider>());
            joints[j] = sphere.transform;
        }
    }

    void OnDestroy()
    {
        if (client != null && client.IsConnected) client.Disconnect();
    }
}
